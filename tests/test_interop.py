"""webdataset's own pipeline over a prepared dataset, with every shard checked against the manifest."""

import shutil

import pyarrow.parquet as pq
import pytest

from pipeline.storage.remote import ShardChecksumError
from pipeline.stream.interop import shard_urls, webdataset_pipeline


def test_a_webdataset_pipeline_yields_every_sample_of_the_split_once(small_dataset):
    manifest = str(small_dataset / "manifest.json")
    want = sorted(r["key"] for r in pq.read_table(small_dataset / "index.parquet").to_pylist()
                  if r["same_area"] == "train")
    samples = list(webdataset_pipeline(manifest, "same_area/train"))
    assert sorted(s["__key__"] for s in samples) == want and len(want) > 3
    assert all({"json", "pano.jpg", "sat.png"} <= set(s) for s in samples)
    shuffled = [s["__key__"] for s in webdataset_pipeline(manifest, "same_area/train", shuffle_shards=True, seed=1)]
    assert sorted(shuffled) == want
    assert all(url.endswith(".tar") and url.startswith(str(small_dataset)) for url in
               shard_urls(manifest, "same_area/train"))


def test_a_shard_whose_bytes_changed_is_refused_before_any_of_its_samples(small_dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(small_dataset, copy)
    tar = sorted((copy / "shards" / "images").rglob("*.tar"))[0]
    data = bytearray(tar.read_bytes())
    data[700] ^= 0xFF  # inside the first member's bytes: the tar still parses
    tar.write_bytes(bytes(data))
    with pytest.raises(ShardChecksumError, match=tar.name):
        list(webdataset_pipeline(str(copy / "manifest.json"), "all"))
