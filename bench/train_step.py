"""CPU training step of a small config with glibc's default allocator against the trainer's
`keep_freed_memory` (pipeline/settings/allocator.py), alternated in fresh processes in one run.

    .venv/bin/python bench/train_step.py [--config configs/train/wide.yaml] [--rounds 3] [--steps 40]

Tokens are random, shaped like the synthetic test world's (18 x 36 and 18 x 18, 32-d).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _batch(b: int) -> dict:
    from viewbridge import geometry

    cams = torch.rand(b, 2, dtype=torch.float64).numpy() * 20 - 10
    r, t = geometry.pose_from_camera(cams, torch.zeros(b, dtype=torch.float64).numpy())
    return {"grd_dino": torch.randn(b, 18, 36, 32).half(), "sat_dino": torch.randn(b, 18, 18, 32).half(),
            "gsd": torch.full((b,), 0.3), "sat_size": torch.full((b,), 256.0),
            "R": torch.tensor(r, dtype=torch.float32), "t": torch.tensor(t, dtype=torch.float32),
            "yaw": torch.zeros(b)}


def measure(config: str, steps: int, keep: bool, threads: int) -> dict:
    """Seconds and minor page faults per training step in this process."""
    from pipeline.commands.training import train_config
    from pipeline.settings.allocator import keep_freed_memory
    from viewbridge.model.config import ModelConfig
    from viewbridge.model.viewbridge import ViewBridge
    from viewbridge.train import TrainConfig, train_step

    if keep:
        keep_freed_memory()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = train_config(config, ())
    model_cfg = ModelConfig.from_section(cfg["model"], 32)
    tc = TrainConfig(**cfg["train"], model=model_cfg, known_orientation=True)
    model = ViewBridge(model_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr)
    g = torch.Generator().manual_seed(0)
    batches = [_batch(cfg["stream"]["batch_size"]) for _ in range(8)]

    for b in batches:  # warm-up
        train_step(model, opt, b, tc, g)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    for i in range(steps):
        train_step(model, opt, batches[i % len(batches)], tc, g)
    seconds = time.perf_counter() - start
    return {"s_per_step": seconds / steps,
            "faults_per_step": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "train" / "wide.yaml"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", choices=("default", "keep"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.config, args.steps, args.child == "keep", args.threads)))
        return
    rows = {"default": [], "keep": []}
    for _ in range(args.rounds):
        for mode in rows:
            out = subprocess.run([sys.executable, __file__, "--child", mode, "--config", args.config,
                                  "--steps", str(args.steps), "--threads", str(args.threads)],
                                 capture_output=True, text=True, check=True, cwd=ROOT)
            rows[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'allocator':<10} {'s/step (each round)':<28} {'page faults/step':>16}")
    for mode, runs in rows.items():
        times = " ".join(f"{r['s_per_step']:.3f}" for r in runs)
        print(f"{mode:<10} {times:<28} {sum(r['faults_per_step'] for r in runs) / len(runs):16.0f}")
    mean = {m: sum(r["s_per_step"] for r in runs) / len(runs) for m, runs in rows.items()}
    print(f"kept / default step time: {mean['keep'] / mean['default']:.2f}")


if __name__ == "__main__":
    main()
