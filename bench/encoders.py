"""Stored-image encoders side by side, one run on one core: encode time, bytes and the stream's decode
time per sample for the satellite crop (PNG levels and strategies, JPEG) and the panorama (JPEG
qualities), at the default output sizes (630 px crops at 0.12 m/px, 714 x 1428 panoramas).

    .venv/bin/python bench/encoders.py [--panoramas 24] [--work /tmp/vb-bench-encoders]

The pixels are those `prepare` stores for a synthetic VIGOR world rendered at VIGOR's source sizes
(2048 x 1024 panoramas, 640 px tiles).
"""

from __future__ import annotations

import os
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np

from bench.common import parse_args, synth_world
from pipeline.prepare.job import prepare
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config
from pipeline.storage.members import decode_member

SAT_SETTINGS = {
    "png level 1": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]),
    "png level 3 (default)": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 3]),
    "png level 6": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 6]),
    "png OpenCV default (RLE)": (".png", []),
    "png level 3, RLE": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_STRATEGY,
                                  cv2.IMWRITE_PNG_STRATEGY_RLE]),
    "png level 1, filtered": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
                                       cv2.IMWRITE_PNG_STRATEGY_FILTERED]),
    "jpg q95": (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95]),
    "jpg q90": (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90]),
}
PANO_SETTINGS = {f"jpg q{q}": (".jpg", [cv2.IMWRITE_JPEG_QUALITY, q]) for q in (95, 90, 85)}


def stored_images(work: Path, panoramas: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(panoramas, satellite crops) as `prepare` stores them at the default sizes."""
    world, data = synth_world(work / "world", "vigor", panoramas), work / "ds"
    if not (data / "manifest.json").exists():
        prepare(read_vigor(str(world)), load_config("vigor"), data, workers=2, progress=False)
    panos, sats = [], []
    for tar_path in sorted((data / "shards" / "images").rglob("*.tar")):
        with tarfile.open(tar_path) as tar:
            for m in tar:
                ext = m.name.partition(".")[2]
                if ext in ("pano.jpg", "sat.png"):
                    (panos if ext == "pano.jpg" else sats).append(decode_member(ext, tar.extractfile(m).read()))
    return panos, sats


def measure(images: list[np.ndarray], ext: str, params: list[int], reference_psnr: bool) -> dict:
    start = time.perf_counter()
    blobs = [cv2.imencode(ext, img, params)[1].tobytes() for img in images]
    encode_ms = (time.perf_counter() - start) / len(images) * 1e3
    start = time.perf_counter()
    decoded = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR_RGB) for b in blobs]
    decode_ms = (time.perf_counter() - start) / len(images) * 1e3
    row = {"encode_ms": encode_ms, "kb": sum(map(len, blobs)) / len(blobs) / 1e3, "decode_ms": decode_ms}
    if reference_psnr:
        mse = np.mean([np.mean((d[..., ::-1].astype(np.float64) - i) ** 2) for d, i in zip(decoded, images,
                                                                                            strict=True)])
        row["psnr_db"] = float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)
    return row


def main() -> None:
    args = parse_args(__doc__, 24, "/tmp/vb-bench-encoders")
    panos, sats = stored_images(Path(args.work), args.panoramas)
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:1])
    cv2.setNumThreads(1)
    print(f"{len(sats)} satellite crops {sats[0].shape[:2]}, {len(panos)} panoramas {panos[0].shape[:2]}; one core")
    print(f"{'image':<6} {'setting':<26} {'encode ms':>9} {'kB':>8} {'decode ms':>9} {'PSNR dB':>8}")
    for kind, images, settings in (("sat", sats, SAT_SETTINGS), ("pano", panos, PANO_SETTINGS)):
        for name, (ext, params) in settings.items():
            r = measure(images, ext, params, reference_psnr=True)
            print(f"{kind:<6} {name:<26} {r['encode_ms']:9.1f} {r['kb']:8.1f} {r['decode_ms']:9.1f} "
                  f"{r['psnr_db']:8.1f}")


if __name__ == "__main__":
    main()
