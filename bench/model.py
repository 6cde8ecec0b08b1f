"""Model benchmarks: training samples/s and inference latency of the paper configuration on this
machine, with cached features against an online backbone, in one run.

    .venv/bin/python bench/model.py [--batch 1] [--steps 3]

Cached: DINOv2-L-shaped tokens (51 x 102 and 45 x 45, 1024-d) as the stream delivers them. Online:
the same step preceded by a backbone forward on both images (DINOv2-small architecture with
random weights at 322 x 644 / 322 x 322: a ViT-L at FG2's 714 x 1428 does not fit a CPU budget;
on a GPU, pass --online-size 714x1428 --online-arch large).
"""

from __future__ import annotations

import argparse
import time

import torch
from transformers import Dinov2Config, Dinov2Model

from pipeline.commands.training import train_config
from viewbridge import geometry
from viewbridge.model.config import ModelConfig
from viewbridge.model.viewbridge import ViewBridge
from viewbridge.train import TrainConfig, train_step

ARCH = {"small": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536),
        "large": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096)}


def batch(b: int, device: str) -> dict:
    r, t = geometry.pose_from_camera(torch.zeros(2).numpy(), 0.0)
    return {"grd_dino": torch.randn(b, 51, 102, 1024, device=device).half(),
            "sat_dino": torch.randn(b, 45, 45, 1024, device=device).half(),
            "gsd": torch.full((b,), 0.12, device=device), "sat_size": torch.full((b,), 630, device=device),
            "R": torch.tensor(r, dtype=torch.float32, device=device).expand(b, 2, 2),
            "t": torch.tensor(t, dtype=torch.float32, device=device).expand(b, 2),
            "height": torch.zeros(b, 158, 158, device=device), "yaw": torch.zeros(b, device=device)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--online-size", default="322x644")
    ap.add_argument("--online-arch", default="small", choices=sorted(ARCH))
    args = ap.parse_args()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    section = train_config(None, ())  # configs/train/vigor.yaml: the paper configuration
    cfg = TrainConfig(**section["train"], model=ModelConfig.from_section(section["model"], 1024))
    model = ViewBridge(cfg.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    data = batch(args.batch, device)
    h, w = (int(v) for v in args.online_size.split("x"))
    backbone = Dinov2Model(Dinov2Config(**ARCH[args.online_arch], patch_size=14)).to(device).eval()

    def step(online: bool) -> None:
        if online:
            with torch.no_grad():
                backbone(pixel_values=torch.rand(args.batch, 3, h, w, device=device))
                backbone(pixel_values=torch.rand(args.batch, 3, h, h, device=device))
        train_step(model, opt, data, cfg, g)

    def timed(fn, n):
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(n):
            fn()
        if device == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - start) / n

    rss_before = peak_rss_gb()
    cached = timed(lambda: step(False), args.steps)
    step_peak = peak_rss_gb()
    online = timed(lambda: step(True), max(args.steps - 1, 1))
    model.eval()
    with torch.no_grad():
        one = {k: v[:1] for k, v in data.items()}
        infer = timed(lambda: model(one["grd_dino"], one["sat_dino"], one["gsd"], one["sat_size"]), args.steps)
        infer_r = timed(lambda: model(one["grd_dino"], one["sat_dino"], one["gsd"], one["sat_size"],
                                      use_ransac=True, generator=g), args.steps)
    params = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"device {device}; paper configuration ({params:.1f} M parameters); batch {args.batch}")
    print(f"training, cached features:  {args.batch / cached:.3f} samples/s ({cached:.2f} s/step)")
    print(f"training, online backbone ({args.online_arch} at {args.online_size}): {args.batch / online:.3f} samples/s "
          f"({online:.2f} s/step); cached is {online / cached:.2f}x faster")
    print(f"inference latency, batch 1: {infer * 1e3:.0f} ms; with RANSAC {infer_r * 1e3:.0f} ms")
    print(f"peak resident memory: {rss_before:.2f} GB before the first step, {step_peak:.2f} GB after the "
          f"training steps at batch {args.batch} (run --batch 1 and --batch 2 for the per-sample slope)")


def peak_rss_gb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


if __name__ == "__main__":
    main()
