"""Publishing never destroys a published copy: content-addressed files, manifest last."""

import json
import shutil

import pyarrow.parquet as pq
import pytest

import pipeline.commands.publish
from pipeline.commands.publish import PublishError, publish
from pipeline.commands.verify import verify
from pipeline.storage.dataset import open_dataset, read_sample
from tests.conftest import built_once, run_prepare, small_config


@pytest.fixture(scope="module")
def second_version(vigor_world, tmp_path_factory):
    """The same world prepared with another config: other shards, other tables."""
    return built_once(tmp_path_factory, "jpg_dataset", lambda out: run_prepare(
        vigor_world, out, small_config("sat.codec=jpg")))[0]


def test_failed_publish_over_a_copy_leaves_it_valid(small_dataset, second_version, tmp_path, monkeypatch):
    dest = tmp_path / "mirror"
    publish(str(small_dataset / "manifest.json"), str(dest), progress=False)
    old_manifest = (dest / "manifest.json").read_text()
    assert verify(str(dest / "manifest.json")).ok
    real_write, writes = pipeline.commands.publish._write, []

    def failing_write(url, data):
        writes.append(url)
        if len(writes) > 3:
            raise OSError(28, "No space left on device", url)
        real_write(url, data)

    monkeypatch.setattr(pipeline.commands.publish, "_write", failing_write)
    with pytest.raises(OSError, match="No space left"):
        publish(str(second_version / "manifest.json"), str(dest), progress=False)
    assert (dest / "manifest.json").read_text() == old_manifest  # the readers' manifest is untouched
    report = verify(str(dest / "manifest.json"))
    assert report.ok and report.samples == 32
    monkeypatch.setattr(pipeline.commands.publish, "_write", real_write)
    (dest / "previous.json").write_text(old_manifest)  # a reader still holding the old manifest
    publish(str(second_version / "manifest.json"), str(dest), progress=False)
    assert json.loads((dest / "manifest.json").read_text())["config_hash"] != json.loads(old_manifest)["config_hash"]
    assert verify(str(dest / "manifest.json")).ok and verify(str(dest / "previous.json")).ok
    index = pq.read_table(dest / "index.parquet").to_pylist()  # the contract: shard = url as in the manifest
    urls = {s["url"] for s in json.loads((dest / "manifest.json").read_text())["shards"]}
    assert len(index) == 32 and {r["shard"] for r in index} <= urls
    sample = read_sample(open_dataset(str(dest / "manifest.json")), index[0]["key"])
    assert "sat.jpg" in sample


def test_republishing_unchanged_shards_uploads_nothing(small_dataset, tmp_path):
    dest = tmp_path / "mirror"
    first = publish(str(small_dataset / "manifest.json"), str(dest), progress=False)
    again = publish(str(small_dataset / "manifest.json"), str(dest), progress=False)
    assert first["bytes"] > 0 and again["bytes"] == 0 and again["reused"] == again["shards"]


def test_publishing_into_the_source_folder_is_refused(small_dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(small_dataset, data)
    with pytest.raises(PublishError, match="itself"):
        publish(str(data / "manifest.json"), str(data) + "/", progress=False)
    assert verify(str(data / "manifest.json")).ok
