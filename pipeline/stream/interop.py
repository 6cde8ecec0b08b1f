"""Other people's pipelines over a prepared dataset: webdataset, and Hugging Face ``datasets``.

``webdataset_pipeline(manifest, split)`` is a ``webdataset.DataPipeline`` over the split's tar files of
one stage (``images`` by default; ``dinov2`` and ``height`` tars hold the same keys in the same order).
Every shard is fetched through the dataset (inside it, bounded) and checked against the manifest's
size and sha256 before a single sample of it is yielded; a changed shard raises
:class:`pipeline.storage.remote.ShardChecksumError`. Shards are split over DDP nodes and DataLoader workers as
webdataset does (``split_by_node``, ``split_by_worker``).

Hugging Face ``datasets`` reads WebDataset tars with its ``webdataset`` builder, without checksums:
verify first, then pass the URLs::

    pipeline verify DATASET/manifest.json
    datasets.load_dataset("webdataset", data_files={"train": shard_urls(manifest, "same_area/train")},
                          split="train", streaming=True)
"""

from __future__ import annotations

import io
from collections.abc import Iterator

from pipeline.storage.dataset import Dataset, open_dataset
from viewbridge.errors import UserError


def split_entries(dataset: Dataset, split: str, stage: str = "images") -> list[dict]:
    """The manifest's shard entries (every tar part) of ``split`` for ``stage``, in manifest order."""
    splits = dataset.manifest["splits"]
    if split != "all" and split not in splits:
        raise UserError(f"{dataset.url}: no split {split!r}; available: all, {', '.join(sorted(splits))}")
    groups = None if split == "all" else set(splits[split])
    entries = [e for e in dataset.manifest["shards"]
               if e["stage"] == stage and (groups is None or e["group"] in groups)]
    if not entries:
        stages = sorted({e["stage"] for e in dataset.manifest["shards"]})
        raise UserError(f"{dataset.url}: no {stage!r} shards in split {split!r} (stages: {', '.join(stages)})")
    return entries


def shard_urls(manifest: str | Dataset, split: str, stage: str = "images") -> list[str]:
    """Absolute URLs of the split's tar files (for tools that take a URL list)."""
    dataset = open_dataset(manifest)
    return [dataset.shard_url(e["url"]) for e in split_entries(dataset, split, stage)]


def verified_streams(dataset: Dataset, entries: dict[str, dict]):
    """A webdataset stage: ``{"url": ...}`` items in, ``{"url", "stream"}`` out, each stream holding the
    shard's bytes once they matched the manifest's size and sha256."""
    def stage(items: Iterator[dict]) -> Iterator[dict]:
        for item in items:
            entry = entries[item["url"]]
            yield {"url": item["url"], "stream": io.BytesIO(dataset.read_shard(entry))}
    return stage


def webdataset_pipeline(manifest: str | Dataset, split: str, stage: str = "images", shuffle_shards: bool = False,
                        seed: int = 0):
    """A ``webdataset.DataPipeline`` yielding the split's samples as webdataset dicts (``__key__`` and
    the raw bytes of each member), every shard checked first. Add webdataset's own stages after it
    (``.decode(...)``, ``.to_tuple(...)``, ``.batched(...)``)."""
    try:
        import webdataset as wds
    except ImportError:
        raise UserError("webdataset is not installed: pip install 'viewbridge[webdataset]'") from None
    dataset = open_dataset(manifest)
    entries = {dataset.shard_url(e["url"]): e for e in split_entries(dataset, split, stage)}
    return wds.DataPipeline(
        wds.SimpleShardList(list(entries), seed=seed if shuffle_shards else None), wds.split_by_node,
        wds.split_by_worker, verified_streams(dataset, entries), wds.tariterators.tar_file_expander,
        wds.tariterators.group_by_keys)
