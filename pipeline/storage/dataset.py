"""A prepared dataset opened once: its manifest fetched, schema-checked and resolved, then handed to
the stream, the trainer, the evaluators, verify, inspect and report instead of a URL each of them
loads again. Every reader takes a manifest URL or a :class:`Dataset` (``open_dataset``)."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.settings.datasets import DatasetKind, dataset_kind
from pipeline.storage.manifest import read_manifest, shard_url, table_url
from pipeline.storage.members import decode_member
from pipeline.storage.remote import check_inside, fetch_verified, read_parquet
from pipeline.storage.shards import iter_samples
from viewbridge.errors import UserError

MAX_TABLE_BYTES = 4 << 30  # the index of all of VIGOR with its semi-positives is about 80 MB


@dataclass(frozen=True)
class Dataset:
    url: str  # the manifest's URL: shard and table paths resolve against it
    manifest: dict
    sha256: str = ""  # of the manifest's bytes: the dataset's identity in checkpoints and results

    @property
    def kind(self) -> str:
        """The dataset's name (vigor | dressd | cvfm)."""
        return self.manifest["dataset"]

    @property
    def description(self) -> DatasetKind:
        """What the pipeline knows of this kind of dataset (``pipeline/settings/datasets.py``)."""
        return dataset_kind(self.kind)

    def has(self, member: str) -> bool:
        """Whether the dataset holds a tar member of this extension (e.g. ``grd_dino.npy``)."""
        return member in self.manifest["fields"]

    def feature_width(self) -> int | None:
        """Channels of the cached DINOv2 tokens as the manifest records them; None without the
        stage, or for a manifest written before the width was recorded."""
        entry = self.manifest["fields"].get("grd_dino.npy")
        return entry.get("channels") if entry and isinstance(entry.get("channels"), int) else None

    def shard_url(self, relative: str) -> str:
        """The URL of a shard the manifest names (relative to it)."""
        return shard_url(self.url, relative)

    def table_url(self, name: str) -> str:
        """Where the ``index`` or ``quarantine`` table is (a published copy names its own path)."""
        return table_url(self.url, self.manifest, name)

    def table(self, name: str, columns: list[str] | None = None):
        """The ``index`` or ``quarantine`` table (pyarrow): inside the dataset, at most
        ``MAX_TABLE_BYTES`` read."""
        url = self.table_url(name)
        check_inside(url, self.url)
        return read_parquet(url, columns=columns, max_bytes=MAX_TABLE_BYTES)

    def read_shard(self, entry: dict) -> bytes:
        """The bytes of a shard the manifest lists (``entry``), inside the dataset, checked against its
        size and sha256 before anyone reads a member (:class:`pipeline.storage.remote.ShardChecksumError`)."""
        url = self.shard_url(entry["url"])
        check_inside(url, self.url)
        return fetch_verified(url, entry["sha256"], entry["bytes"])

    def shards_of(self, keys: list[str]) -> dict[str, str]:
        """key -> its images-stage shard (index.parquet's ``shard``), from one read of the index;
        keys the index does not hold are left out."""
        index = self.table("index", columns=["key", "shard"])
        hit = index.filter(pc.is_in(index["key"], value_set=pa.array(keys, pa.string())))
        return dict(zip(hit["key"].to_pylist(), hit["shard"].to_pylist(), strict=True))


def open_dataset(source: str | Dataset, allow_unsafe: bool = False) -> Dataset:
    """A :class:`Dataset` for a manifest URL (read and checked now), or ``source`` itself."""
    if isinstance(source, Dataset):
        return source
    return Dataset(source, *read_manifest(source, allow_unsafe=allow_unsafe))


class SampleError(UserError):
    """A sample that cannot be read or has no images (the message says why)."""


def stored_images(sample: dict, dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(panorama, satellite crop) of a sample read by :func:`read_sample`."""
    if "pano.jpg" not in sample:
        raise SampleError(f"{dataset.url}: a fields-only CVFM build has no images to draw on; rebuild the "
                           "pairs to look at with images (`pipeline build-cvfm --accept-list keys.txt`)")
    return sample["pano.jpg"], next(v for k, v in sample.items() if k.startswith("sat."))


def read_sample(dataset: Dataset, key: str, shard: str | None = None) -> dict:
    """{ext: decoded member} of one sample, from every stage's shard.

    ``shard``: the sample's images-stage shard (index.parquet's column), when the caller has read
    the index already (:meth:`Dataset.shards_of`); else the index is read for this key."""
    if shard is None:
        shard = dataset.shards_of([key]).get(key)
        if shard is None:
            raise SampleError(f"{key!r} is not in {dataset.url} (see index.parquet for the keys)")
    name = next((e["name"] for e in dataset.manifest["shards"] if e["url"] == shard), None)
    sample: dict = {}
    for entry in dataset.manifest["shards"]:  # every stage's parts of that shard
        if entry["name"] != name:
            continue
        for k, members in iter_samples(io.BytesIO(dataset.read_shard(entry)), entry["url"]):
            if k == key:
                sample.update({ext: decode_member(ext, d) for ext, d in members.items()})
    return sample
