"""`pipeline publish`: copy a prepared dataset to any fsspec URL, verify it there, manifest last.

Nothing a published manifest refers to is ever overwritten (docs/architecture.md, "Publishing"):
shards and tables go to content-addressed paths (``<name>-<sha256[:16]>.tar``), so an upload
that fails half-way over an earlier version leaves that version whole, and a shard that did not
change is not uploaded again. The new ``manifest.json`` is written last (on a local destination
under a temporary name, then renamed): readers see the old dataset or the new one, never a mix.
Superseded files stay until removed by hand.
"""

from __future__ import annotations

import hashlib
import json
import os
import posixpath
from pathlib import Path

import fsspec
from tqdm import tqdm

from pipeline.storage.atomic import write_bytes_atomic
from pipeline.storage.dataset import Dataset, open_dataset
from pipeline.storage.manifest import TABLES
from pipeline.storage.output_guard import OWNER_MARKER, claim_output, owner_marker
from pipeline.storage.remote import ShardChecksumError, fetch_verified, is_local, local_path, read_url, with_retries
from viewbridge.errors import UserError


class PublishError(UserError):
    pass


def _write(url: str, data: bytes) -> None:
    def once() -> None:
        with fsspec.open(url, "wb") as f:
            f.write(data)

    with_retries(once, url)


def _write_last(url: str, data: bytes) -> None:
    """The manifest: atomically replaced on a local disk; one PUT elsewhere (atomic on object stores)."""
    if is_local(url):
        write_bytes_atomic(local_path(url), data)
    else:
        _write(url, data)


def claim_destination(dest: str) -> None:
    """A local folder is claimed like every output folder (pipeline.storage.output_guard); elsewhere the same
    rule through fsspec: a destination that holds files but not our marker is refused."""
    if is_local(dest):
        claim_output(Path(local_path(dest)), "publish")
        return
    fs, root = fsspec.core.url_to_fs(dest)
    marker = f"{root}/{OWNER_MARKER}"
    if fs.exists(marker):
        return
    if fs.exists(root) and fs.ls(root, detail=False):
        raise PublishError(f"{dest}: holds files that pipeline did not publish (no {OWNER_MARKER}); nothing there "
                           "was changed. Publish to a new or empty folder")
    _write(f"{dest}/{OWNER_MARKER}", json.dumps(owner_marker("publish")).encode())


def content_path(relative: str, sha256: str) -> str:
    """``shards/images/g/x.tar`` -> ``shards/images/g/x-<sha256[:16]>.tar``: one name per content."""
    stem, ext = posixpath.splitext(relative)
    return f"{stem}-{sha256[:16]}{ext}"


def _present(url: str, sha256: str, nbytes: int) -> bool:
    """Whether ``url`` already holds exactly these bytes (so it need not be written again)."""
    try:
        fetch_verified(url, sha256, nbytes)
    except (FileNotFoundError, OSError, ShardChecksumError):
        return False
    return True


def _same_folder(source_manifest: str, dest: str) -> bool:
    src = source_manifest.rsplit("/", 1)[0] if "/" in source_manifest else "."
    if is_local(src) and is_local(dest):
        return os.path.realpath(local_path(src)) == os.path.realpath(local_path(dest))
    return src.rstrip("/") == dest.rstrip("/")


def _put(url: str, data: bytes, sha256: str) -> bool:
    """Write ``data`` to a content-addressed ``url`` unless it is there; verify it. True if written."""
    if _present(url, sha256, len(data)):
        return False
    _write(url, data)
    if not _present(url, sha256, len(data)):
        raise OSError(f"{url}: the uploaded copy does not match the manifest's checksum")
    return True


def publish(source: str | Dataset, dest: str, progress: bool = True) -> dict:
    """Upload shards and tables to content-addressed paths (verified before and after), then the manifest."""
    dataset = open_dataset(source)
    manifest, manifest_url = dataset.manifest, dataset.url
    dest = dest.rstrip("/")
    if _same_folder(manifest_url, dest):
        raise PublishError(f"{dest}: is the folder of {manifest_url} itself; publish to another folder")
    claim_destination(dest)
    uploaded, reused = 0, 0
    published = json.loads(json.dumps(manifest))
    for shard in tqdm(published["shards"], desc="publish", unit="shard", disable=not progress):
        data = dataset.read_shard(shard)
        shard["url"] = content_path(shard["url"], shard["sha256"])
        if _put(f"{dest}/{shard['url']}", data, shard["sha256"]):
            uploaded += len(data)
        else:
            reused += 1
    renamed = {old["url"]: new["url"] for old, new in zip(manifest["shards"], published["shards"], strict=True)}
    published["tables"], tables = {}, {}
    for name in TABLES:
        data = read_url(dataset.table_url(name))
        if name == "index":
            data = _index_with_urls(data, renamed)
        sha = hashlib.sha256(data).hexdigest()
        published["tables"][name] = content_path(f"tables/{name}.parquet", sha)
        _put(f"{dest}/{published['tables'][name]}", data, sha)
        tables[name] = data
    _write_last(f"{dest}/manifest.json", json.dumps(published, indent=1, sort_keys=True).encode())
    for name, data in tables.items():  # the contract's plain names, for readers that do not read `tables`
        _write(f"{dest}/{name}.parquet", data)
    return {"shards": len(manifest["shards"]), "bytes": uploaded, "reused": reused,
            "manifest": f"{dest}/manifest.json"}


def _index_with_urls(data: bytes, renamed: dict[str, str]) -> bytes:
    """The index table with its ``shard`` column naming the published (content-addressed) URLs."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(pa.BufferReader(data))
    if "shard" in table.column_names and table.num_rows:
        urls = pa.array([renamed.get(u, u) for u in table["shard"].to_pylist()], pa.string())
        table = table.set_column(table.column_names.index("shard"), "shard", urls)
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()
