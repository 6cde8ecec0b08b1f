"""Dask orchestration of `pipeline prepare`: plan, submit one task per shard, resume, collect.

A shard task writes its tar under a temporary name, renames it, then writes its commit marker
(``_commits/<stage>/<shard>.json``: index rows, quarantine rows, size, sha256). A rerun keeps every
shard whose marker matches the config hash and redoes the rest. The manifest is written last.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline.model_stages import model_stage, models, stage_names
from pipeline.model_stages.task import build_model_shard
from pipeline.prepare import manifest_writer
from pipeline.prepare.sample_builder import builder_for, quarantine_from
from pipeline.prepare.sources.common import check_complete
from pipeline.prepare.stage_hashes import config_hash, stage_hash
from pipeline.settings.console import library_log_level
from pipeline.storage.atomic import TEMP_TAG, atomic_write
from pipeline.storage.commits import (
    COMMITS,
    SHARDS,
    commit,
    marker_files,
    marker_parts,
    marker_path,
    read_marker,
    shard_path,
)
from pipeline.storage.members import encode_member
from pipeline.storage.output_guard import check_not_foreign, claim_output, output_lock
from pipeline.storage.records import BadInput, Sample
from pipeline.storage.remote import file_digest
from pipeline.storage.shards import PartWriter, tar_bytes, write_json_atomic
from pipeline.storage.tables import BASE_INDEX_COLUMNS, INDEX_TYPES, QUARANTINE_TYPES, typed_table

IMAGES = "images"
JSON_ALLOWANCE = 2048  # bytes a sample's json member is counted at when choosing its tar part


@dataclass
class ShardPlan:
    name: str
    group: str
    samples: list[Sample]

    def url(self, stage: str) -> str:
        return shard_path(stage, self.group, self.name)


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


def build_image_shard(plan: ShardPlan, config: dict, out: str, chash: str) -> dict:
    """The Dask task: one shard of the images stage; returns its commit marker."""
    out_dir = Path(out)
    rows, quarantine = [], []
    bytes_by_member: Counter = Counter()
    writer = PartWriter(out_dir, plan.url(IMAGES), int(config["shard_bytes"]))
    build = builder_for(config["dataset"])
    for sample in plan.samples:
        try:
            row, sample_members = build(sample, config)
        except BadInput as err:
            quarantine.append({**quarantine_from(sample, err).__dict__, "stage": IMAGES})
            continue
        except Exception as err:  # noqa: BLE001 - one sample's failure never stops the job: it is reported
            detail = f"{sample.pano_path} / {sample.sat_path}: {type(err).__name__}: {err}"
            quarantine.append({**quarantine_from(sample, BadInput("sample_error", detail)).__dict__, "stage": IMAGES})
            continue
        # the json (not yet encoded: it names the part) is counted at a fixed allowance
        row["shard"] = writer.place(tar_bytes([JSON_ALLOWANCE, *(len(d) for _, d in sample_members)]))
        members = [(f"{sample.key}.json", encode_member("json", row)),
                   *((f"{sample.key}.{ext}", data) for ext, data in sample_members)]
        writer.add(members)
        for name, data in members:
            bytes_by_member[name.split(".", 1)[1]] += len(data)
        rows.append(row)
    return commit(out_dir, IMAGES, plan.name, plan.group, len(rows), chash,
                  {"rows": rows, "quarantine": quarantine, "bytes_by_member": dict(bytes_by_member)}, writer.close())


TRANSIENT_REASONS = frozenset({"read_error"})  # quarantined for a failure that another try may not meet


def load_committed(out: Path, stage: str, plan: ShardPlan, chash: str, retry_transient: bool = False) -> dict | None:
    """The shard's marker if it is complete and made with this config, else None.

    A kept tar is re-hashed: a shard changed in place (same size, other bytes) is redone, not kept.
    With ``retry_transient``, a shard that quarantined a sample for a transient reason (a read error
    that outlasted the retries) is redone too, so a rerun re-attempts exactly those samples' shards.
    """
    marker = read_marker(marker_path(out, stage, plan.name))
    if marker is None or marker["config_hash"] != chash:
        return None
    if retry_transient and any(q.get("reason") in TRANSIENT_REASONS for q in marker.get("quarantine", [])):
        return None
    for part in marker_parts(marker):
        tar = out / part["url"]
        if not tar.is_file() or file_digest(tar, part["bytes"]) != (part["bytes"], part["sha256"]):
            return None
    return marker


@contextlib.contextmanager
def dask_client(workers: int, scheduler: str | None):
    """A client for ``scheduler`` or for a new LocalCluster of ``workers`` processes."""
    from dask.distributed import Client, LocalCluster

    level = library_log_level()  # errors only, unless -v (importing Dask set its own levels)
    logging.getLogger("distributed").setLevel(level)
    if scheduler:
        with Client(scheduler, timeout="30s") as client:
            client.run(warm_worker)
            yield client
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0",  # a free loopback port: not every interface, not 8787
                      silence_logs=level) as cluster, Client(cluster) as client:
        client.run(warm_worker)
        yield client


def warm_worker() -> None:
    """Import the tasks' modules once per worker, before any task is timed or run."""
    import pipeline.prepare.job  # noqa: F401  (the task functions: torch, OpenCV, fsspec, the stages)


def run_tasks(client, plans: list[ShardPlan], config: dict, out: Path, chash: str,
              progress: bool) -> list[dict]:
    """Submit one task per shard; markers come back as they finish (retried on worker loss)."""

    futures = [client.submit(build_image_shard, p, config, str(out), chash, key=f"shard-{p.name}",
                             pure=False, retries=3) for p in plans]
    return collect_markers(futures, sum(len(p.samples) for p in plans), "prepare", progress,
                           lambda m: m["nsamples"] + len(m["quarantine"]))


def clean_output(out: Path) -> None:
    """``--overwrite``: remove what jobs of ours wrote here and nothing else: each commit marker and
    the shard it names (inside ``shards/``), the tables, the manifest; then folders left empty."""
    shards = (out / SHARDS).resolve()
    for path in marker_files(out):
        marker = read_marker(path)
        parts = marker_parts(marker) if marker is not None else []
        for url in (part.get("url") for part in parts if isinstance(part, dict)):
            tar = (out / url).resolve() if isinstance(url, str) else None
            if tar is not None and tar.is_relative_to(shards) and tar.suffix == ".tar":
                tar.unlink(missing_ok=True)
        path.unlink()
    for name in ("manifest.json", "index.parquet", "quarantine.parquet"):
        (out / name).unlink(missing_ok=True)
    for folder in (SHARDS, COMMITS):
        for sub in sorted((out / folder).glob("**/"), key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):  # not empty: it holds files of someone else's
                sub.rmdir()


def remove_temp_files(out: Path) -> None:
    """Temporary files of our writers (their names carry ``atomic.TEMP_TAG``) where our jobs write:
    the folder itself, ``_commits/<stage>/`` and ``shards/<stage>/<group>/``; nothing else."""
    for pattern in (f".*.{TEMP_TAG}-*", f"{COMMITS}/*/.*.{TEMP_TAG}-*", f"{SHARDS}/*/*/.*.{TEMP_TAG}-*"):
        for p in out.glob(pattern):
            p.unlink(missing_ok=True)


def stage_plan(config: dict, stages: tuple[str, ...]) -> dict[str, dict]:
    """{model stage: its facts} for the requested model stages; checks their weights first.

    The facts (``hash``, and what made the stage: its config ``section``, ``weights``,
    ``weights_sha256``, the weights' ``model_config``) go into every commit marker, so a stage
    carried over by a later run is described from its markers, not from that run's config."""
    facts = {}
    for stage in stages:
        if stage == IMAGES:
            continue
        spec = model_stage(stage)
        weights = config[stage]["weights"]
        if not weights:
            raise models.ModelError(f"stage {stage} needs a weights folder ({spec.weights_flag} PATH)")
        model_config = spec.check_weights(weights)
        sha = models.weights_sha256(weights)
        facts[stage] = {"hash": stage_hash(config, stage, sha), "images_hash": config_hash(config),
                        "section": config[stage], "weights": weights,
                        "weights_sha256": sha, "model_config": model_config}
    return facts


def _submit_model_stage(client, stage: str, plans: list[ShardPlan], images: dict[str, dict], config: dict,
                        out: Path, facts: dict, workers: int):
    resource = config["models"].get("resource")
    return [client.submit(build_model_shard, p.name, p.group, stage, config, str(out),
                          {**facts, "images_sha256": images[p.name]["sha256"],
                           "images_parts": [part["url"] for part in marker_parts(images[p.name])]}, workers,
                          key=f"{stage}-{p.name}", pure=False, retries=3,
                          resources={resource: 1} if resource else None) for p in plans]


def collect_markers(futures, total: int, desc: str, progress: bool, count) -> list[dict]:
    """The markers of ``futures`` as their tasks finish, a progress bar of ``total`` samples advanced
    by ``count(marker)``."""
    from dask.distributed import as_completed

    markers = []
    with tqdm(total=total, unit="sample", desc=desc, disable=not progress) as bar:
        for fut in as_completed(futures):
            marker = fut.result()
            markers.append(marker)
            bar.update(count(marker))
    return markers


def _stage_markers(out: Path, stage: str, plans: list[ShardPlan], chash: str, images: dict[str, dict]) -> dict | None:
    """Markers of an earlier run of ``stage`` that cover every shard of this images stage, each
    made from the images shard that is there now."""
    found = {}
    for p in plans:
        m = read_marker(marker_path(out, stage, p.name))
        if m is None or m.get("images_hash") != chash or not _made_from(m, images[p.name]):
            return None
        found[p.name] = m
    return found


def _made_from(stage_marker: dict, images_marker: dict) -> bool:
    """Whether a model-stage shard was computed from this images shard (markers written before
    ``images_sha256`` was recorded are taken as such)."""
    return stage_marker.get("images_sha256", images_marker["sha256"]) == images_marker["sha256"]


def prepare(source_index, config: dict, out: str | Path, workers: int = 2,
            scheduler: str | None = None, overwrite: bool = False, progress: bool = True,
            on_client=None, stages: tuple[str, ...] = (IMAGES,), allow_partial: bool = False,
            retry_quarantined: bool = True) -> PrepareResult:
    """Run the images stage (resumed) and the requested model stages; write tables and manifest.

    A root whose present cities lack split files is refused unless ``allow_partial``. A rerun redoes
    the shards that quarantined a sample for a transient reason (``read_error``) unless
    ``retry_quarantined`` is False; the model stages of a redone shard are redone with it."""
    out = Path(out)
    check_complete(source_index.info, allow_partial)
    facts = stage_plan(config, stages)
    chash = config_hash(config)
    claim_output(out, "prepare")
    with output_lock(out, config["dataset"], chash):
        if overwrite:
            clean_output(out)
        else:
            check_not_foreign(out, config["dataset"], chash, source_index.info)
        return _prepare_locked(source_index, config, out, workers, scheduler, progress, on_client, facts, chash,
                               retry_quarantined)


def _prepare_locked(source_index, config: dict, out: Path, workers: int, scheduler: str | None, progress: bool,
                    on_client, facts: dict[str, dict], chash: str, retry_quarantined: bool) -> PrepareResult:
    """The body of :func:`prepare`, run while this job holds the output folder's lock."""
    plans = plan_shards(source_index.samples, int(config["shard_size"]))
    markers: dict[str, dict] = {p.name: m for p in plans
                                if (m := load_committed(out, IMAGES, p, chash, retry_quarantined))}
    todo = [p for p in plans if p.name not in markers]
    model_markers: dict[str, dict[str, dict]] = {}
    model_todo: dict[str, list[ShardPlan]] = {}
    for stage, stage_facts in facts.items():
        model_markers[stage] = {p.name: m for p in plans if p.name in markers
                                and (m := load_committed(out, stage, p, stage_facts["hash"]))
                                and _made_from(m, markers[p.name])}
        model_todo[stage] = [p for p in plans if p.name not in model_markers[stage]]
    started = ready = finished = time.perf_counter()
    processed = 0
    if todo or any(model_todo.values()):
        with dask_client(workers, scheduler) as client:
            ready = time.perf_counter()
            if on_client:
                on_client(client)
            for m in run_tasks(client, todo, config, out, chash, progress):
                markers[m["name"]] = m
            processed = sum(len(p.samples) for p in todo)
            for stage, plans_left in model_todo.items():
                plans_left = [p for p in plans_left if markers[p.name]["shard"]]
                futures = _submit_model_stage(client, stage, plans_left, markers, config, out, facts[stage], workers)
                total = sum(markers[p.name]["nsamples"] for p in plans_left)
                for m in collect_markers(futures, total, stage, progress, lambda m: m["nsamples"]):
                    model_markers[stage][m["name"]] = m
            finished = time.perf_counter()  # before the cluster shuts down
    seconds = finished - ready
    remove_temp_files(out)
    stale = []
    for stage in stage_names():  # stages computed by earlier runs stay part of the dataset, if made from these images
        if stage not in model_markers and any(marker_path(out, stage, p.name).is_file() for p in plans):
            if found := _stage_markers(out, stage, plans, chash, markers):
                model_markers[stage] = found
            else:
                stale.append(stage)
    model_markers = {s: model_markers[s] for s in stage_names() if s in model_markers}  # the registry's order, always
    ordered = [markers[p.name] for p in plans]
    stage_ordered = {s: [ms[p.name] for p in plans if p.name in ms] for s, ms in model_markers.items()}
    dropped = {k for ms in stage_ordered.values() for m in ms for k in m["missing_keys"]}
    quarantine = [{**q.__dict__, "stage": "source"} for q in source_index.quarantine] + [
        q for m in ordered for q in m["quarantine"]] + [
        q for ms in stage_ordered.values() for m in ms for q in m["quarantine"]]
    rows = [r for m in ordered for r in m["rows"] if r["key"] not in dropped]
    write_table(out / "index.parquet", rows, INDEX_TYPES, BASE_INDEX_COLUMNS)
    write_table(out / "quarantine.parquet", quarantine, QUARANTINE_TYPES, QUARANTINE_TYPES)
    counts = {"input": source_index.inputs, "written": len(rows), "quarantined": len(quarantine)}
    by_reason = dict(sorted(Counter(q["reason"] for q in quarantine).items()))
    manifest_file = None
    rate = counts["quarantined"] / max(counts["input"], 1)
    if rate <= float(config.get("max_error_rate", 1.0)):
        manifest = manifest_writer.build_manifest(config, chash, source_index.info, ordered, counts,
                                               by_reason, stage_ordered)
        manifest_file = out / "manifest.json"
        write_json_atomic(manifest_file, manifest)
    return PrepareResult(manifest_file, counts, by_reason,
                         sum(m["bytes"] for m in ordered), seconds, ready - started, len(todo),
                         len(plans) - len(todo),
                         {**source_index.info, "error_rate": rate, "processed_samples": processed,
                          "stage_bytes": sum(m["bytes"] for ms in stage_ordered.values() for m in ms),
                          "stages": [IMAGES, *stage_ordered], "stale_stages": stale,
                          "storage": manifest_writer.storage(ordered, stage_ordered, counts["written"])})


def write_table(path: Path, rows: list[dict], types: dict, empty_columns) -> None:
    """Parquet of ``rows`` typed by ``types`` (pipeline.storage.tables); an empty table keeps ``empty_columns``."""
    table = typed_table(rows, types, empty_columns)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))
