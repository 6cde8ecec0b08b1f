"""`pipeline publish`: copy a prepared dataset to any fsspec URL, verify it there, manifest last."""

from __future__ import annotations

import hashlib
import json

import fsspec
from tqdm import tqdm

from pipeline.manifest import load_manifest, shard_url
from pipeline.remote import fetch_verified, read_url, with_retries


def _write(url: str, data: bytes) -> None:
    def once() -> None:
        with fsspec.open(url, "wb") as f:
            f.write(data)

    with_retries(once, url)


def publish(manifest_url: str, dest: str, progress: bool = True) -> dict:
    """Upload shards (verified before and after), the index tables, then the manifest."""
    manifest = load_manifest(manifest_url)
    dest = dest.rstrip("/")
    uploaded = 0
    for shard in tqdm(manifest["shards"], desc="publish", unit="shard", disable=not progress):
        data = fetch_verified(shard_url(manifest_url, shard["url"]), shard["sha256"], shard["bytes"])
        target = f"{dest}/{shard['url']}"
        _write(target, data)
        back = read_url(target)
        if len(back) != shard["bytes"] or hashlib.sha256(back).hexdigest() != shard["sha256"]:
            raise OSError(f"{target}: the uploaded copy does not match the manifest's checksum")
        uploaded += len(data)
    for name in ("index.parquet", "quarantine.parquet"):
        _write(f"{dest}/{name}", read_url(shard_url(manifest_url, name)))
    _write(f"{dest}/manifest.json", json.dumps(manifest, indent=1, sort_keys=True).encode())
    return {"shards": len(manifest["shards"]), "bytes": uploaded, "manifest": f"{dest}/manifest.json"}
