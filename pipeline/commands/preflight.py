"""`pipeline prepare --dry-run`: what a job will read, write and cost, before any shard is written.

The layout and labels are read as the job reads them (no image is opened for the plan). A few
sampled inputs then go through the images stage in this process (nothing is written) to measure
seconds and bytes per sample; model-stage bytes follow from the configured sizes and dtypes, and
their time from one forward pass at the configured input size when weights are given.
"""

from __future__ import annotations

import time
from collections import Counter

from pipeline.model_stages import model_stage
from pipeline.prepare.job import plan_shards
from pipeline.prepare.sample_builder import builder_for
from pipeline.prepare.sources.common import missing_split_lines
from pipeline.storage.members import encode_member
from pipeline.storage.records import SPLIT_NAMES, BadInput
from pipeline.storage.shards import tar_bytes


def shard_file_bytes(members: float) -> int:
    """A tar file's size for this many member bytes: two end blocks, padded to 10240-byte records."""
    return int(-(-(members + 1024) // 10240) * 10240)


def measure_images(samples, config: dict, count: int) -> dict:
    """Seconds and tar bytes per sample of the images stage on ``count`` evenly sampled inputs."""
    build = builder_for(config["dataset"])
    picked = samples[:: max(len(samples) // max(count, 1), 1)][:count]
    seconds, sizes, failed = [], [], Counter()
    for sample in picked:
        start = time.perf_counter()
        try:
            row, members = build(sample, config)
        except BadInput as err:
            failed[err.reason] += 1
            continue
        seconds.append(time.perf_counter() - start)
        sizes.append(tar_bytes([len(encode_member("json", {**row, "shard": "shards/images/" + "x" * 60}))]
                               + [len(data) for _, data in members]))
    return {"measured": len(seconds), "failed": dict(failed),
            "seconds": sum(seconds) / len(seconds) if seconds else None,
            "bytes": sum(sizes) / len(sizes) if sizes else None}


def one_core(measure, config: dict) -> float:
    """``measure(config)`` with torch on one thread: the per-sample cost on one core, which the
    estimate divides among the workers (each runs its model on cores / workers threads)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return measure(config)
    finally:
        torch.set_num_threads(threads)


def preflight(source_index, config: dict, stages: tuple[str, ...], workers: int, measure: int = 8) -> dict:
    """The plan of a prepare job: samples per split, shards, what is missing, bytes and time."""
    samples = source_index.samples
    per_split = {}
    for name in SPLIT_NAMES:
        protocol, role = name.split("/")
        per_split[name] = sum(1 for s in samples if s.roles.get(protocol) == role)
    missing = [q for q in source_index.quarantine if q.reason == "missing_file"]
    shard_sizes = [len(p.samples) for p in plan_shards(samples, int(config["shard_size"]))]
    images = measure_images(samples, config, measure)
    plan = {"samples": len(samples), "inputs": source_index.inputs, "per_split": per_split,
            "shards": len(shard_sizes), "label_folder":
            source_index.info.get("label_folder"), "cities": source_index.info.get("cities", []),
            "missing_cities": source_index.info.get("missing_cities", []),
            "missing_splits": source_index.info.get("missing_splits", []),
            "missing_split_files": missing_split_lines(source_index.info),
            "missing_files": [q.detail for q in missing],
            "quarantined": dict(Counter(q.reason for q in source_index.quarantine)),
            "stages": {"images": {"bytes_per_sample": images["bytes"], "seconds_per_sample": images["seconds"],
                                  "measured_on": images["measured"], "failed": images["failed"]}}}
    for stage in stages:
        if stage == "images":
            continue
        spec = model_stage(stage)
        nbytes, what = spec.stored_bytes(config)
        seconds = one_core(spec.time_forward, config) if config[stage].get("weights") else None
        plan["stages"][stage] = {"bytes_per_sample": nbytes, "width": what, "seconds_per_sample": seconds}
    cap = int(config["shard_bytes"])
    for s in plan["stages"].values():  # tar parts of at most shard_bytes: a sample is never split
        per_part = max(1, cap // max(int(s["bytes_per_sample"] or 0), 1))
        s["parts"] = sum(-(-n // per_part) for n in shard_sizes)
    written = len(samples)
    plan["bytes_total"] = sum(shard_file_bytes(n * (s["bytes_per_sample"] or 0)) for s in plan["stages"].values()
                              for n in shard_sizes)
    known = [s["seconds_per_sample"] for s in plan["stages"].values() if s["seconds_per_sample"] is not None]
    plan["seconds_total"] = sum(known) * written / max(workers, 1) if known else None
    plan["workers"] = workers
    return plan


def format_plan(plan: dict) -> str:
    lines = [f"dry run: nothing written. labels: {plan['label_folder']}",
             f"  cities: {', '.join(plan['cities'])}"
             + (f"; missing: {', '.join(plan['missing_cities'])}" if plan["missing_cities"] else ""),
             f"  samples: {plan['samples']} of {plan['inputs']} inputs in {plan['shards']} shards",
             "  per split: " + ", ".join(f"{k} {v}" for k, v in plan["per_split"].items())]
    if plan["missing_splits"]:
        lines.append(f"  splits with no city present: {', '.join(plan['missing_splits'])}")
    if plan["missing_split_files"]:
        lines.append("  split files missing (partial download; prepare refuses it without --allow-partial):")
        lines += [f"    {line}" for line in plan["missing_split_files"]]
    if plan["quarantined"]:
        lines.append("  would be quarantined: " + ", ".join(f"{k} {v}" for k, v in sorted(plan["quarantined"].items())))
    lines += [f"    missing: {d}" for d in plan["missing_files"][:20]]
    if len(plan["missing_files"]) > 20:
        lines.append(f"    ... and {len(plan['missing_files']) - 20} more missing files")
    for stage, s in plan["stages"].items():
        secs = f"{s['seconds_per_sample'] * 1e3:.0f} ms" if s["seconds_per_sample"] is not None else "not measured"
        size = f"{s['bytes_per_sample'] / 1e3:.1f} kB" if s["bytes_per_sample"] else "unknown"
        extra = f" (measured on {s['measured_on']} inputs)" if "measured_on" in s else f" ({s['width']})"
        lines.append(f"  stage {stage}: {size} and {secs} per sample on one core{extra}; {s['parts']} tar parts")
    unmeasured = [k for k, s in plan["stages"].items() if s["seconds_per_sample"] is None]
    minutes = (f", about {plan['seconds_total'] / 60:.1f} min with {plan['workers']} workers"
               if plan["seconds_total"] else "")
    lines.append(f"  estimate: {plan['bytes_total'] / 1e9:.2f} GB written{minutes}"
                 + (f" (time without {', '.join(unmeasured)}: give its weights to measure it)" if unmeasured else "")
                 + ("; model stages timed on CPU at batch 1, a GPU worker is far faster"
                    if len(plan["stages"]) > len(unmeasured) + 1 else ""))
    return "\n".join(lines)
