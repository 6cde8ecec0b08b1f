"""What a split reads: the manifest resolved into its shards (every stage's tar parts, checked
URLs, samples a stage left out) and the member that holds each requested field, narrowed by
``cities`` / ``keys`` from the index."""

from __future__ import annotations

from pipeline.model_stages import stream_fields
from pipeline.storage.dataset import Dataset
from pipeline.storage.manifest import load_manifest, shard_url
from pipeline.storage.remote import check_relative_url
from pipeline.stream.options import ShardRef, StreamConfig, StreamError, yaw_limit

# Stream field -> the tar member extensions that can hold it: the images stage's, then every model stage's.
IMAGE_MEMBERS = {"pano": ("pano.jpg",), "sat": ("sat.png", "sat.jpg"), "meta": ("json",)}


def field_members() -> dict[str, tuple[str, ...]]:
    """Stream field -> the member extensions that can hold it: the images stage's, then every
    registered model stage's (read when a stream opens, so a stage registered later is known)."""
    return {**IMAGE_MEMBERS, **{f: (spec.member,) for f, spec in stream_fields().items()}}


IMAGE_FIELDS = ("pano", "sat")  # decoded straight into the batch's uint8 buffers


def resolve(config: StreamConfig) -> tuple[dict, list[ShardRef], dict[str, str]]:
    """(manifest, shards of the split in manifest order, field -> member extension)."""
    manifest = config.manifest or load_manifest(config.manifest_url, allow_unsafe=config.allow_unsafe)
    if config.split != "all" and config.split not in manifest["splits"]:
        raise StreamError(f"{config.manifest_url}: no split {config.split!r}; "
                          f"available: all, {', '.join(sorted(manifest['splits']))}")
    yaw_limit(config.orientation)
    members, known = {}, field_members()
    for f in config.fields:
        if f not in known:
            raise StreamError(f"unknown field {f!r}; known: {', '.join(known)}")
        ext = next((e for e in known[f] if e in manifest["fields"]), None)
        if ext is None:
            raise StreamError(f"{config.manifest_url}: field {f!r} is not in this dataset (it has "
                              f"{', '.join(sorted(manifest['fields']))}); run its prepare stage first")
        members[f] = ext
    members.setdefault("meta", "json")
    stages = {manifest["fields"][ext]["stage"] for ext in members.values()}
    groups = ({s["group"] for s in manifest["shards"]} if config.split == "all"
              else set(manifest["splits"][config.split]))
    by_name: dict[str, dict[str, list[dict]]] = {}
    for entry in manifest["shards"]:
        if entry["group"] in groups:
            by_name.setdefault(entry["name"], {}).setdefault(entry["stage"], []).append(entry)
    refs = []
    for name, entries in by_name.items():
        missing_stage = stages - set(entries)
        if missing_stage:
            raise StreamError(f"{config.manifest_url}: shard {name} has no {sorted(missing_stage)} stage")
        urls, skip = {}, set()
        for stage in stages:
            parts = sorted(entries[stage], key=lambda e: e.get("part", 0))
            if not config.allow_unsafe:
                for e in parts:
                    check_relative_url(e["url"], config.manifest_url)
            urls[stage] = [(shard_url(config.manifest_url, e["url"]), e["sha256"], e["bytes"]) for e in parts]
            skip |= {k for e in parts for k in e.get("missing_keys", [])}
        count = sum(e["nsamples"] for e in entries["images"]) - len(skip)
        refs.append(ShardRef(name, count, urls, frozenset(skip)))
    if config.cities is not None or config.keys is not None:
        refs = filtered(config, manifest, refs)
    return manifest, refs, members


def filtered(config: StreamConfig, manifest: dict, refs: list[ShardRef]) -> list[ShardRef]:
    """The split's shards narrowed to ``config.cities`` and ``config.keys`` (from the index): each
    kept shard lists its kept keys and counts them, so the order stays exact and resumable. A city
    or key that the split does not hold is refused."""
    index = Dataset(config.manifest_url, manifest).table("index", columns=["key", "shard", "city"]).to_pylist()
    name_of = {e["url"]: e["name"] for e in manifest["shards"] if e["stage"] == "images"}
    split = {ref.name for ref in refs}
    rows = [r for r in index if name_of.get(r["shard"]) in split]
    where = f"{config.manifest_url}: split {config.split!r}"
    if config.cities is not None:
        present = sorted({r["city"] for r in rows})
        unknown = sorted(set(config.cities) - set(present))
        if unknown:
            raise StreamError(f"{where} has no samples of {', '.join(unknown)}; its cities: {', '.join(present)}")
        rows = [r for r in rows if r["city"] in config.cities]
    if config.keys is not None:
        wanted = set(config.keys)
        missing = sorted(wanted - {r["key"] for r in rows})
        if missing:
            raise StreamError(f"{where}: {len(missing)} of the {len(wanted)} keys are not among its samples"
                              f"{' of ' + ', '.join(config.cities) if config.cities else ''} (first: "
                              f"{', '.join(missing[:3])})")
        rows = [r for r in rows if r["key"] in wanted]
    kept: dict[str, set[str]] = {}
    for r in rows:
        kept.setdefault(name_of[r["shard"]], set()).add(r["key"])
    out = []
    for ref in refs:
        keys = frozenset(kept.get(ref.name, set()) - ref.skip_keys)
        if keys:
            out.append(ShardRef(ref.name, len(keys), ref.urls, ref.skip_keys, keys))
    return out
