"""build-cvfm throughput against its floor, in one run.

The floor is the projection alone: one vectorised numpy expression per pair
(``geometry.pano_to_sat`` on the depth grid, with the valid mask) on pre-decoded depth maps. The
job (one Dask worker) includes reading and checking the pair's files, decoding the depth map,
the field, its statistics, encoding and writing shards, index and manifest; it is measured with
``--fields-only`` and with the images (decode, align, crop, re-encode). Usage:
    .venv/bin/python bench/cvfm_throughput.py [--pairs 192] [--workers 1] [--shard-size 500]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from bench.common import synth_world
from pipeline.prepare.job import prepare
from pipeline.prepare.source_images import decode_depth
from pipeline.prepare.sources import read_source
from pipeline.settings.config import load_config
from pipeline.stages.cvfm import correspondence_field, depth_grid
from pipeline.storage.depth import PRESETS
from viewbridge import geometry


def floor_projection(depth: np.ndarray, pano_wh: tuple[int, int], size: int, gsd: float, max_m: float):
    """The projection as one vectorised expression (no caching of anything between pairs)."""
    x, y = depth_grid(*depth.shape, pano_wh)
    sx, sy, dist = geometry.pano_to_sat(x, y, np.nan_to_num(depth), pano_wh, (size / 2, size / 2), gsd)
    return np.isfinite(depth) & (dist <= max_m) & (sx >= 0) & (sx < size) & (sy >= 0) & (sy < size)


def per_second(n: int, fn) -> float:
    start = time.perf_counter()
    fn()
    return n / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pairs", type=int, default=192, help="synthetic pairs (about 8 per split group)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", default=None, help="default /tmp/vb-bench-cvfm-<pairs>")
    ap.add_argument("--shard-size", type=int, default=500)
    args = ap.parse_args()
    work = Path(args.work or f"/tmp/vb-bench-cvfm-{args.pairs}")
    world = synth_world(work / "world", "dressd", args.pairs)
    config = load_config("cvfm")
    source = read_source("cvfm", str(world), config)
    depths = [decode_depth(Path(s.extra["depth"]).read_bytes(), s.extra["depth"], PRESETS["dressd"], (256, 512))
              for s in source.samples]
    pano_wh = (config["pano"]["width"], config["pano"]["height"])
    size, gsd = config["sat"]["size"], config["sat"]["gsd"]
    max_m = config["max_distance_m"]

    def floor() -> float:
        return per_second(len(depths), lambda: [floor_projection(d, pano_wh, size, gsd, max_m) for d in depths])

    floors, figures = [floor()], {}
    for mode in ("fields-only", "with images"):  # the floor is measured around each job (shared, noisy machine)
        overrides = (f"shard_size={args.shard_size}", *(("store_images=false",) if mode == "fields-only" else ()))
        job_config = load_config("cvfm", overrides=overrides)
        shutil.rmtree(work / "out", ignore_errors=True)
        result = prepare(read_source("cvfm", str(world), job_config), job_config, work / "out",
                         workers=args.workers, progress=False)
        figures[mode] = result.counts["written"] / result.seconds
        floors.append(floor())
    cached = per_second(len(depths), lambda: [correspondence_field(d, pano_wh, (size / 2, size / 2), gsd, size, max_m)
                                              for d in depths])
    ref = float(np.median(floors))
    print(f"pairs: {len(depths)}; floor (one-expression projection, pre-decoded): median {ref:.1f} pairs/s "
          f"of {', '.join(f'{f:.1f}' for f in floors)}")
    print(f"the job's projection alone (ray table cached per grid): {cached:.1f} pairs/s")
    for mode, rate in figures.items():
        print(f"build-cvfm {mode}, {args.workers} worker(s): {rate:.1f} pairs/s ({rate / ref:.3f} of the floor)")


if __name__ == "__main__":
    main()
