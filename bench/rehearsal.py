"""Full-size rehearsal: a synthetic VIGOR world at VIGOR's source sizes (2048 x 1024 JPEG panoramas,
640 px PNG tiles), prepared stage by stage at the default output sizes, against the dry run's plan.

    .venv/bin/python bench/rehearsal.py [--panoramas 1000] [--model-panoramas 48] [--vitl-panoramas 8]

Stages, each on its own world so the run fits a CPU machine:
- images on ``--panoramas``;
- DINOv2 of ViT-S/14 shape (random, saved by transformers, FG2's 714 x 1428 and 630 inputs) and pseudo-heights
  (Depth Anything V2 of ViT-S shape) on ``--model-panoramas``;
- DINOv2 of ViT-L/14 shape on ``--vitl-panoramas``.
Per stage: seconds per sample on one core (job seconds x workers / samples), peak resident memory per
worker (Dask workers restarted before each stage), bytes per sample, and the dry run's estimates.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

from bench.common import parse_args, synth_world
from pipeline.commands.preflight import preflight
from pipeline.prepare.job import prepare
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config

WORKERS = 2


def reset_peak_rss() -> None:
    """Restart this process's peak-RSS counter (Linux: a forked worker inherits its parent's peak)."""
    Path("/proc/self/clear_refs").write_text("5")


def peak_rss_mb() -> float:
    """Peak resident memory since the last reset (VmHWM), in MB."""
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith("VmHWM"))
    return int(line.split()[1]) / 1024


def saved_models(folder: Path) -> dict[str, Path]:
    """Random models of the real architectures' shapes, saved by transformers."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, Dinov2Model

    from pipeline.model_stages.models import v2_out_indices

    torch.manual_seed(0)
    shapes = {"vits": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536),
              "vitl": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096)}
    paths = {}
    for name, shape in shapes.items():
        paths[name] = folder / f"dinov2-{name}14"
        if not paths[name].exists():
            Dinov2Model(Dinov2Config(**shape, patch_size=14)).save_pretrained(paths[name])
    paths["depth"] = folder / "depth-anything-v2-small"
    if not paths["depth"].exists():
        backbone = Dinov2Config(**shapes["vits"], patch_size=14, image_size=518, out_indices=v2_out_indices(12),
                                out_features=[f"stage{i}" for i in v2_out_indices(12)], reshape_hidden_states=False,
                                apply_layernorm=True)
        depth = DepthAnythingConfig(backbone_config=backbone.to_dict(), reassemble_hidden_size=384,
                                    neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64, head_hidden_size=32,
                                    depth_estimation_type="relative")
        DepthAnythingForDepthEstimation(depth).save_pretrained(paths["depth"])
    return paths


def run_stage(client, root: Path, out: Path, config: dict, stages: tuple[str, ...], stage: str) -> dict:
    """Run ``stages`` (earlier ones already committed in ``out``) and report the newest one."""
    source = read_vigor(str(root))
    plan = preflight(source, config, (stage,), WORKERS, measure=4)
    client.restart(timeout="300s")
    client.run(reset_peak_rss)
    result = prepare(source, config, out, workers=WORKERS, scheduler=client.scheduler.address, progress=False,
                     stages=stages)
    rss = max(client.run(peak_rss_mb).values())
    manifest = json.loads((out / "manifest.json").read_text())
    written = result.counts["written"]
    measured = manifest["storage"]["bytes_per_sample_by_stage"][stage]
    estimate = plan["stages"][stage]
    return {"stage": stage, "samples": written, "seconds_per_sample": result.seconds * WORKERS / written,
            "estimated_seconds": estimate["seconds_per_sample"], "peak_worker_mb": rss,
            "bytes_per_sample": measured, "estimated_bytes": estimate["bytes_per_sample"],
            "job_seconds": result.seconds}


def main() -> None:
    args = parse_args(__doc__, 1000, "/tmp/vb-rehearsal", ("--model-panoramas", {"type": int, "default": 48}),
                      ("--vitl-panoramas", {"type": int, "default": 8}))  # --panoramas 0: no images-only world
    from dask.distributed import Client, LocalCluster

    work = Path(args.work)
    models = saved_models(work / "models")
    rows = []
    with LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        for name, panoramas, steps in (
                ("images", args.panoramas, [("images", {})]),
                ("vits", args.model_panoramas, [("images", {}), ("dinov2", {"dinov2": models["vits"]}),
                                                ("height", {"height": models["depth"]})]),
                ("vitl", args.vitl_panoramas, [("images", {}), ("dinov2", {"dinov2": models["vitl"]})])):
            if not panoramas:
                continue
            root, out = synth_world(work / f"world-{panoramas}", "vigor", panoramas, WORKERS), work / f"ds-{name}"
            shutil.rmtree(out, ignore_errors=True)
            config = load_config("vigor", overrides=("dinov2.batch_size=2", "height.batch_size=2"))
            done: tuple[str, ...] = ()
            for stage, weights in steps:
                for section, path in weights.items():
                    config[section]["weights"] = str(path)
                done = (*done, stage)
                row = run_stage(client, root, out, config, done, stage)
                rows.append({"world": name, **row})
                print(json.dumps(rows[-1]), flush=True)
    print(f"\n{'world':<7} {'stage':<7} {'samples':>7} {'s/sample':>9} {'est.':>7} {'peak MB':>8} "
          f"{'kB/sample':>10} {'est. kB':>9}")
    for r in rows:
        est_s = "-" if r["estimated_seconds"] is None else f"{r['estimated_seconds']:.3f}"
        print(f"{r['world']:<7} {r['stage']:<7} {r['samples']:>7} {r['seconds_per_sample']:9.3f} {est_s:>7} "
              f"{r['peak_worker_mb']:8.0f} {r['bytes_per_sample'] / 1e3:10.1f} {r['estimated_bytes'] / 1e3:9.1f}")


if __name__ == "__main__":
    main()
