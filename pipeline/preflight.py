"""`pipeline prepare --dry-run`: what a job will read, write and cost, before any shard is written.

The layout and labels are read as the job reads them (no image is opened for the plan). A few
sampled inputs then go through the images stage in this process (nothing is written) to measure
seconds and bytes per sample; model-stage bytes follow from the configured sizes and dtypes, and
their time from one forward pass at the configured input size when weights are given.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

from pipeline.jobs import plan_shards
from pipeline.records import SPLIT_NAMES, BadInput
from pipeline.sample_builder import BUILDERS, sample_json

TAR_HEADER = 512  # bytes of one tar member header; each member is padded to a multiple of 512


def tar_bytes(member_sizes: list[int]) -> int:
    """Bytes a tar of members of these sizes takes (headers and padding, no end blocks)."""
    return sum(TAR_HEADER + -(-n // 512) * 512 for n in member_sizes)


def shard_file_bytes(members: float) -> int:
    """A tar file's size for this many member bytes: two end blocks, padded to 10240-byte records."""
    return int(-(-(members + 1024) // 10240) * 10240)


def npy_bytes(shape: tuple[int, ...], itemsize: int) -> int:
    """Bytes of a .npy file of this shape (the format's 128-byte header for small shapes)."""
    n = itemsize
    for d in shape:
        n *= d
    return 128 + n


def _hidden_size(weights: str | None) -> tuple[int, str]:
    if weights and (Path(weights) / "config.json").is_file():
        return int(json.loads((Path(weights) / "config.json").read_text())["hidden_size"]), weights
    return 1024, "assumed ViT-L/14 (no weights folder given)"


def model_stage_bytes(config: dict, stage: str) -> tuple[int, str]:
    """Bytes per sample of a model stage's tar members, and where the width came from."""
    cfg = config[stage]
    if stage == "dinov2":
        channels, source = _hidden_size(cfg.get("weights"))
        itemsize = 1 if cfg["dtype"] == "int8" else 2
        sizes = []
        for h, w in (cfg["pano_input"], cfg["sat_input"]):
            sizes.append(npy_bytes((h // 14, w // 14, channels), itemsize))
            if cfg["dtype"] == "int8":
                sizes.append(npy_bytes((h // 14, w // 14, 1), 2))
        return tar_bytes(sizes), f"{channels} channels ({source})"
    sizes = [npy_bytes((cfg["size"], cfg["size"]), 2), npy_bytes((cfg["bev_n"], cfg["bev_n"]), 1)]
    return tar_bytes(sizes), f"{cfg['size']} px height map"


def measure_images(samples, config: dict, count: int) -> dict:
    """Seconds and tar bytes per sample of the images stage on ``count`` evenly sampled inputs."""
    build = BUILDERS[config["dataset"]]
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
        sizes.append(tar_bytes([len(sample_json({**row, "shard": "shards/images/" + "x" * 60}))]
                               + [len(data) for _, data in members]))
    return {"measured": len(seconds), "failed": dict(failed),
            "seconds": sum(seconds) / len(seconds) if seconds else None,
            "bytes": sum(sizes) / len(sizes) if sizes else None}


def model_seconds(config: dict, stage: str) -> float | None:
    """Seconds of one forward pass per sample at the configured input size (None without weights)."""
    import torch

    from pipeline import models
    from pipeline.stages.height import model_input_size

    cfg = config[stage]
    if not cfg.get("weights"):
        return None
    if stage == "dinov2":
        model = models.load_dinov2(cfg["weights"], "cpu", "float32")
        inputs = [tuple(cfg["pano_input"]), tuple(cfg["sat_input"])]
    else:
        model = models.load_depth_anything(cfg["weights"], "cpu", "float32")
        inputs = [model_input_size((config["sat"]["size"],) * 2)]
    start = time.perf_counter()
    with torch.inference_mode():
        for h, w in inputs:
            model(pixel_values=torch.rand(1, 3, h, w))
    return time.perf_counter() - start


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
            "missing_files": [q.detail for q in missing],
            "quarantined": dict(Counter(q.reason for q in source_index.quarantine)),
            "stages": {"images": {"bytes_per_sample": images["bytes"], "seconds_per_sample": images["seconds"],
                                  "measured_on": images["measured"], "failed": images["failed"]}}}
    for stage in stages:
        if stage == "images":
            continue
        nbytes, what = model_stage_bytes(config, stage)
        plan["stages"][stage] = {"bytes_per_sample": nbytes, "width": what,
                                 "seconds_per_sample": model_seconds(config, stage)}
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
    if plan["quarantined"]:
        lines.append("  would be quarantined: " + ", ".join(f"{k} {v}" for k, v in sorted(plan["quarantined"].items())))
    lines += [f"    missing: {d}" for d in plan["missing_files"][:20]]
    if len(plan["missing_files"]) > 20:
        lines.append(f"    ... and {len(plan['missing_files']) - 20} more missing files")
    for stage, s in plan["stages"].items():
        secs = f"{s['seconds_per_sample'] * 1e3:.0f} ms" if s["seconds_per_sample"] is not None else "not measured"
        size = f"{s['bytes_per_sample'] / 1e3:.1f} kB" if s["bytes_per_sample"] else "unknown"
        extra = f" (measured on {s['measured_on']} inputs)" if "measured_on" in s else f" ({s['width']})"
        lines.append(f"  stage {stage}: {size} and {secs} per sample on one core{extra}")
    unmeasured = [k for k, s in plan["stages"].items() if s["seconds_per_sample"] is None]
    minutes = (f", about {plan['seconds_total'] / 60:.1f} min with {plan['workers']} workers"
               if plan["seconds_total"] else "")
    lines.append(f"  estimate: {plan['bytes_total'] / 1e9:.2f} GB written{minutes}"
                 + (f" (time without {', '.join(unmeasured)}: give its weights to measure it)" if unmeasured else "")
                 + ("; model stages timed on CPU at batch 1, a GPU worker is far faster"
                    if len(plan["stages"]) > len(unmeasured) + 1 else ""))
    return "\n".join(lines)
