"""Commit markers, in one place: where a stage's shard lives and where its marker goes, how a marker
is built and written (atomically, after the shard's tar parts) and read back.

A marker ``_commits/<stage>/<shard>.json`` says the shard is done: its name, group, stage, sample
count, config hash, the stage's own facts (index rows, or the model that made the stage) and the tar
parts it wrote (url, bytes, sha256). A missing or partial marker means not committed."""

from __future__ import annotations

from pathlib import Path

from pipeline.storage.shards import read_json_object, write_json_atomic

MARKER_KEYS = ("shard", "name", "config_hash", "bytes", "sha256")  # what every marker holds
SHARDS, COMMITS = "shards", "_commits"  # the output's folders of tar parts and of commit markers


def shard_path(stage: str, group: str, name: str) -> str:
    """The tar path (relative to the output) of one stage's shard: ``shards/<stage>/<group>/<name>.tar``."""
    return f"{SHARDS}/{stage}/{group}/{name}.tar"


def marker_path(out: Path, stage: str, name: str) -> Path:
    return out / COMMITS / stage / f"{name}.json"


def marker_files(out: Path, stage: str = "*") -> list[Path]:
    """The commit marker files in ``out`` (of one stage, or of all), sorted."""
    return sorted((out / COMMITS).glob(f"{stage}/*.json"))


def commit(out: Path, stage: str, name: str, group: str, nsamples: int, config_hash: str, facts: dict,
           parts: dict) -> dict:
    """Write the commit marker of one stage's shard (last: its tar parts are written) and return it.
    ``facts``: what the stage records (rows and quarantine, or the model that ran); ``parts``: the
    part writer's summary (``shards.PartWriter.close``)."""
    marker = {"name": name, "group": group, "stage": stage, "nsamples": nsamples, "config_hash": config_hash,
              **facts, **parts}
    write_json_atomic(marker_path(out, stage, name), marker)
    return marker


def read_marker(path: Path) -> dict | None:
    """A commit marker, or None when it is missing or not a marker (garbage means not committed)."""
    marker = read_json_object(path)
    return marker if marker is not None and all(k in marker for k in MARKER_KEYS) else None


def marker_parts(marker: dict) -> list[dict]:
    """The tar parts a commit marker names (markers written before parts name their one shard)."""
    if "parts" in marker:
        return marker["parts"]
    return [] if marker["shard"] is None else [{"url": marker["shard"], "nsamples": marker.get("nsamples", 0),
                                                 "bytes": marker["bytes"], "sha256": marker["sha256"]}]
