"""Prepare throughput: the Dask job with 1 and 2 workers against the bare floor, in one run.

The floor is the same read, decode, stage and encode calls in a tight loop in one process
(no Dask, no tar, no markers). Usage:
    .venv/bin/python bench/prepare_throughput.py [--panoramas 80] [--work /tmp/vb-bench]
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from bench.common import parse_args, synth_world
from pipeline.prepare.job import prepare
from pipeline.prepare.sample_builder import build_members
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config


def floor(samples, config) -> float:
    start = time.perf_counter()
    for s in samples:
        build_members(s, config)
    return len(samples) / (time.perf_counter() - start)


def job(source, config, out: Path, workers: int) -> tuple[float, float]:
    shutil.rmtree(out, ignore_errors=True)
    result = prepare(source, config, out, workers=workers, progress=False)
    n = result.counts["written"]
    return n / result.seconds, n / (result.seconds + result.startup_seconds)


def main() -> None:
    args = parse_args(__doc__, 80, "/tmp/vb-bench-prepare", ("--shard-size", {"type": int, "default": 8}))
    work = Path(args.work)
    world = synth_world(work / "world", "vigor", args.panoramas)
    config = load_config("vigor", overrides=(f"shard_size={args.shard_size}",))
    source = read_vigor(str(world))
    samples = source.samples
    floor(samples[:4], config)  # warm caches
    f = floor(samples, config)
    one, one_total = job(source, config, work / "out1", 1)
    two, two_total = job(source, config, work / "out2", 2)
    print(f"samples: {len(samples)} (pano {config['pano']['height']}x{config['pano']['width']}, "
          f"sat {config['sat']['size']} px)")
    print(f"floor (1 process, tight loop): {f:7.2f} samples/s")
    print(f"prepare, 1 worker:             {one:7.2f} samples/s  ({one / f:.2f} of floor; "
          f"{one_total:.2f}/s with cluster start-up)")
    print(f"prepare, 2 workers:            {two:7.2f} samples/s  ({two / one:.2f}x one worker; "
          f"{two_total:.2f}/s with cluster start-up)")


if __name__ == "__main__":
    main()
