"""A prepared dataset opened once: its manifest fetched, schema-checked and resolved, then handed to
the stream, the trainer and the evaluators instead of a URL each of them loads again."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.manifest import load_manifest, table_url
from pipeline.remote import read_parquet


@dataclass(frozen=True)
class Dataset:
    url: str  # the manifest's URL: shard and table paths resolve against it
    manifest: dict

    @property
    def kind(self) -> str:
        """vigor | dressd | cvfm."""
        return self.manifest["dataset"]

    def has(self, member: str) -> bool:
        """Whether the dataset holds a tar member of this extension (e.g. ``grd_dino.npy``)."""
        return member in self.manifest["fields"]

    def feature_width(self) -> int | None:
        """Channels of the cached DINOv2 tokens as the manifest records them; None without the
        stage, or for a manifest written before the width was recorded."""
        entry = self.manifest["fields"].get("grd_dino.npy")
        return entry.get("channels") if entry and isinstance(entry.get("channels"), int) else None

    def table(self, name: str, columns: list[str] | None = None):
        """The ``index`` or ``quarantine`` table (pyarrow), wherever the manifest says it is."""
        return read_parquet(table_url(self.url, self.manifest, name), columns=columns)


def open_dataset(source: str | Dataset, allow_unsafe: bool = False) -> Dataset:
    """A :class:`Dataset` for a manifest URL (read and checked now), or ``source`` itself."""
    if isinstance(source, Dataset):
        return source
    return Dataset(source, load_manifest(source, allow_unsafe=allow_unsafe))
