"""Feature-stage benchmarks, one run: backbone throughput on this machine, the cost of one
training input with cached features against computing them online, and how far a token-column
roll is from running the backbone on the rolled panorama.

    .venv/bin/python bench/features.py [--size 322x644] [--samples 4]

DINOv2-small's real architecture (384-d, 12 layers, patch 14) with random weights: timings do not
depend on the weight values. The roll fidelity does: it is reported for random weights and must be
re-measured with real weights (`--weights /models/dinov2-small`) where they exist.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from transformers import Dinov2Config, Dinov2Model

from pipeline.model_stages import models
from pipeline.stages import features
from pipeline.storage.members import encode_member
from pipeline.synth.vigor_layout import write_vigor_world


def small_dinov2(folder: Path) -> str:
    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
                             intermediate_size=1536, patch_size=14, image_size=518)).save_pretrained(folder)
    return str(folder)


def timed(fn, repeat: int) -> float:
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", default="322x644", help="panorama input HxW (satellite: H x H)")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--weights", default=None, help="a real DINOv2 folder (optional)")
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="vb-bench-features-"))
    path = args.weights or small_dinov2(work / "dinov2-small")
    write_vigor_world(work / "world", panoramas=args.samples, seed=0, workers=2, cities=("Chicago",))
    panos = sorted((work / "world" / "Chicago" / "panorama").iterdir())
    tiles = sorted((work / "world" / "Chicago" / "satellite").iterdir())
    pano_small = cv2.resize(cv2.imread(str(panos[0])), (w, h), interpolation=cv2.INTER_AREA)
    pano_jpg = cv2.imencode(".jpg", pano_small, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    sat_png = cv2.imencode(".png", cv2.resize(cv2.imread(str(tiles[0])), (h, h)))[1].tobytes()
    device, dtype = models.pick_device()
    model = models.load_dinov2(path, device, dtype)
    torch.set_num_threads(2)

    def decode_images():
        return (cv2.imdecode(np.frombuffer(pano_jpg, np.uint8), cv2.IMREAD_COLOR),
                cv2.imdecode(np.frombuffer(sat_png, np.uint8), cv2.IMREAD_COLOR))

    def online():
        pano, sat = decode_images()
        g = features.patch_tokens(model, features.to_model_input([pano], (h, w), "none"), device, dtype)
        s = features.patch_tokens(model, features.to_model_input([sat], (h, h), "none"), device, dtype)
        return g[0], s[0]

    grd, sat = online()
    grd_npy, sat_npy = (encode_member("npy", a.astype(np.float16)) for a in (grd, sat))

    def cached():
        return (np.load(io.BytesIO(grd_npy), allow_pickle=False).astype(np.float32),
                np.load(io.BytesIO(sat_npy), allow_pickle=False).astype(np.float32))

    t_online = timed(online, max(args.samples, 1))
    t_cached = timed(cached, 200)
    batch = [decode_images()[0] for _ in range(args.samples)]
    t_batch = timed(lambda: features.patch_tokens(
        model, features.to_model_input(batch, (h, w), "none"), device, dtype), 1)
    print(f"device {device} ({dtype}), DINOv2-small architecture, panorama {h}x{w}, satellite {h}x{h}")
    print(f"feature stage: {args.samples / t_batch:.2f} panoramas/s (batch of {args.samples})")
    print(f"one training input online (decode 2 images + 2 forward passes): {t_online * 1e3:.1f} ms")
    print(f"one training input cached (read + decode 2 fp16 arrays):      {t_cached * 1e3:.3f} ms")
    print(f"ratio online / cached: {t_online / t_cached:.0f}x")
    pano = decode_images()[0]
    base = features.patch_tokens(model, features.to_model_input([pano], (h, w), "none"), device, dtype)[0]
    for k in (1, base.shape[1] // 4, base.shape[1] // 2):
        rolled_img = np.roll(cv2.resize(pano, (w, h), interpolation=cv2.INTER_AREA), k * 14, axis=1)
        truth = features.patch_tokens(model, features.to_model_input([rolled_img], (h, w), "none"),
                                      device, dtype)[0]
        cos = features.cosine(np.roll(base, k, axis=1), truth)
        print(f"token roll by {k:3d} columns vs backbone on the rolled image: cosine mean {cos.mean():.4f}, "
              f"min {cos.min():.4f}")


if __name__ == "__main__":
    main()
