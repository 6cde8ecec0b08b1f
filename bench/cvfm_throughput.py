"""build-cvfm throughput against its floor, in one run.

The floor is the projection alone: one vectorised numpy expression per pair on pre-decoded depth
maps. The job includes reading and decoding panorama, satellite tile and depth map, the images
stage, encoding and writing shards. Usage:
    .venv/bin/python bench/cvfm_throughput.py [--pairs 48] [--workers 1]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from pipeline.config import load_config
from pipeline.depth import PRESETS, decode_depth
from pipeline.jobs import prepare
from pipeline.sources import read_source
from pipeline.stages.cvfm import correspondence_field
from pipeline.synth.dressd_layout import write_dressd_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", default="/tmp/vb-bench-cvfm")
    args = ap.parse_args()
    work = Path(args.work)
    world = work / "world"
    if not (world / "_synth" / "truth.json").exists():
        write_dressd_world(world, panoramas=args.pairs, seed=0, workers=2)
    config = load_config("cvfm", overrides=("shard_size=8",))
    source = read_source("cvfm", str(world), config)
    depths = [decode_depth(Path(s.extra["depth"]).read_bytes(), s.extra["depth"], PRESETS["dressd"], (256, 512))
              for s in source.samples]
    size, gsd = config["sat"]["size"], config["sat"]["gsd"]
    start = time.perf_counter()
    for d in depths:
        correspondence_field(d, (config["pano"]["width"], config["pano"]["height"]), (size / 2, size / 2), gsd,
                             size, config["max_distance_m"])
    floor = len(depths) / (time.perf_counter() - start)
    shutil.rmtree(work / "out", ignore_errors=True)
    result = prepare(source, config, work / "out", workers=args.workers, progress=False)
    job = result.counts["written"] / result.seconds
    print(f"pairs: {len(depths)}; floor (projection only, pre-decoded): {floor:.1f} pairs/s")
    print(f"build-cvfm job, {args.workers} worker(s): {job:.1f} pairs/s ({job / floor:.3f} of the floor)")



if __name__ == "__main__":
    main()
