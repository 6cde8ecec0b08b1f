"""Dask orchestration of `pipeline prepare`: plan, submit one task per shard, resume, collect.

A shard task writes its tar under a temporary name, renames it, then writes its commit marker
(``_commits/<stage>/<shard>.json``: index rows, quarantine rows, size, sha256). A rerun keeps every
shard whose marker matches the config hash and redoes the rest. The manifest is written last.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline import manifest as manifest_mod
from pipeline.config import config_hash
from pipeline.records import BadInput, QuarantineRow, Sample
from pipeline.sample_builder import build_members, quarantine_from, sample_json
from pipeline.shards import write_json_atomic, write_tar

IMAGES = "images"


@dataclass
class ShardPlan:
    name: str
    group: str
    samples: list[Sample]

    def url(self, stage: str) -> str:
        return f"shards/{stage}/{self.group}/{self.name}.tar"


@dataclass
class PrepareResult:
    manifest_path: Path | None
    counts: dict
    by_reason: dict
    bytes_written: int
    seconds: float  # running the shard tasks (cluster start-up excluded)
    startup_seconds: float
    shards_done: int
    shards_kept: int
    info: dict = field(default_factory=dict)


def plan_shards(samples: list[Sample], shard_size: int) -> list[ShardPlan]:
    """Deterministic plan: samples grouped by split group, sorted by key, cut into shards."""
    groups: dict[str, list[Sample]] = defaultdict(list)
    for s in samples:
        groups[s.group].append(s)
    plans = []
    for group in sorted(groups):
        members = sorted(groups[group], key=lambda s: s.key)
        for i in range(0, len(members), shard_size):
            plans.append(ShardPlan(f"{group}-{i // shard_size:06d}", group,
                                   members[i:i + shard_size]))
    return plans


def marker_path(out: Path, stage: str, plan: ShardPlan) -> Path:
    return out / "_commits" / stage / f"{plan.name}.json"


def build_image_shard(plan: ShardPlan, config: dict, out: str, chash: str) -> dict:
    """The Dask task: one shard of the images stage; returns its commit marker."""
    out_dir = Path(out)
    members, rows, quarantine = [], [], []
    bytes_by_member: Counter = Counter()
    url = plan.url(IMAGES)
    for sample in plan.samples:
        try:
            row, sample_members = build_members(sample, config)
        except BadInput as err:
            quarantine.append(quarantine_from(sample, err).__dict__)
            continue
        row["shard"] = url
        meta = sample_json(row)
        members.append((f"{sample.key}.json", meta))
        bytes_by_member["json"] += len(meta)
        for ext, data in sample_members:
            members.append((f"{sample.key}.{ext}", data))
            bytes_by_member[ext] += len(data)
        rows.append(row)
    size, sha = (write_tar(out_dir / url, members) if members else (0, None))
    marker = {"shard": url if members else None, "name": plan.name, "group": plan.group,
              "stage": IMAGES, "nsamples": len(rows), "bytes": size, "sha256": sha,
              "config_hash": chash, "rows": rows, "quarantine": quarantine,
              "bytes_by_member": dict(bytes_by_member)}
    write_json_atomic(marker_path(out_dir, IMAGES, plan), marker)
    return marker


def load_committed(out: Path, stage: str, plan: ShardPlan, chash: str) -> dict | None:
    """The shard's marker if it is complete and made with this config, else None."""
    path = marker_path(out, stage, plan)
    if not path.is_file():
        return None
    marker = json.loads(path.read_text())
    if marker.get("config_hash") != chash:
        return None
    if marker["shard"] is not None:
        tar = out / marker["shard"]
        if not tar.is_file() or tar.stat().st_size != marker["bytes"]:
            return None
    return marker


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None):
    """A client for ``scheduler`` or for a new LocalCluster of ``workers`` processes."""
    from dask.distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler:
        with Client(scheduler, timeout="30s") as client:
            client.run(warm_worker)
            yield client
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0" if _has_bokeh() else None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.run(warm_worker)
        yield client


def warm_worker() -> None:
    """Import the task's modules once per worker, before any task is timed or run."""
    import pipeline.sample_builder  # noqa: F401  (pulls in OpenCV, fsspec and the stages)


def _has_bokeh() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


def run_tasks(client, plans: list[ShardPlan], config: dict, out: Path, chash: str,
              progress: bool) -> list[dict]:
    """Submit one task per shard; markers come back as they finish (retried on worker loss)."""
    from dask.distributed import as_completed

    futures = [client.submit(build_image_shard, p, config, str(out), chash, key=f"shard-{p.name}",
                             pure=False, retries=3) for p in plans]
    markers = []
    total = sum(len(p.samples) for p in plans)
    with tqdm(total=total, unit="sample", desc="prepare", disable=not progress) as bar:
        for fut in as_completed(futures):
            marker = fut.result()
            markers.append(marker)
            bar.update(marker["nsamples"] + len(marker["quarantine"]))
    return markers


def clean_output(out: Path) -> None:
    for name in ("shards", "_commits", "manifest.json", "index.parquet", "quarantine.parquet"):
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def remove_temp_files(out: Path) -> None:
    for p in out.rglob(".*.tmp-*"):
        p.unlink(missing_ok=True)


def prepare(source_index, config: dict, out: str | Path, workers: int = 2,
            scheduler: str | None = None, overwrite: bool = False, progress: bool = True,
            on_client=None) -> PrepareResult:
    """Run the images stage over a source index and write index, quarantine and manifest."""
    out = Path(out)
    if overwrite:
        clean_output(out)
    out.mkdir(parents=True, exist_ok=True)
    chash = config_hash(config)
    plans = plan_shards(source_index.samples, int(config["shard_size"]))
    kept = {p.name: m for p in plans if (m := load_committed(out, IMAGES, p, chash))}
    todo = [p for p in plans if p.name not in kept]
    markers = dict(kept)
    started = ready = time.perf_counter()
    if todo:
        with dask_client(workers, scheduler) as client:
            ready = time.perf_counter()
            if on_client:
                on_client(client)
            for m in run_tasks(client, todo, config, out, chash, progress):
                markers[m["name"]] = m
    seconds = time.perf_counter() - ready
    remove_temp_files(out)
    ordered = [markers[p.name] for p in plans]
    quarantine = [q.__dict__ for q in source_index.quarantine] + [
        q for m in ordered for q in m["quarantine"]]
    rows = [r for m in ordered for r in m["rows"]]
    write_table(out / "index.parquet", rows, manifest_mod.INDEX_COLUMNS)
    write_table(out / "quarantine.parquet", quarantine, list(QuarantineRow.__dataclass_fields__))
    counts = {"input": source_index.inputs,
              "written": len(rows), "quarantined": len(quarantine)}
    by_reason = dict(sorted(Counter(q["reason"] for q in quarantine).items()))
    manifest_file = None
    rate = counts["quarantined"] / max(counts["input"], 1)
    if rate <= float(config.get("max_error_rate", 1.0)):
        manifest = manifest_mod.build_manifest(config, chash, source_index.info, ordered, counts,
                                               by_reason)
        manifest_file = out / "manifest.json"
        write_json_atomic(manifest_file, manifest)
    return PrepareResult(manifest_file, counts, by_reason,
                         sum(m["bytes"] for m in ordered), seconds, ready - started, len(todo),
                         len(kept),
                         {**source_index.info, "error_rate": rate,
                          "processed_samples": sum(len(p.samples) for p in todo)})


def write_table(path: Path, rows: list[dict], columns: list[str]) -> None:
    """Parquet with at least ``columns`` (typed from the rows; empty tables keep the columns)."""
    if rows:
        table = pa.Table.from_pylist(rows)
    else:
        table = pa.table({c: pa.array([], pa.string()) for c in columns})
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
