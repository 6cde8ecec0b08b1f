"""Stream throughput, all in one run: our stream (images; cached features; over HTTP from
127.0.0.1), the raw-file baseline (FG2/CCVPE style), the bare floor (decoding the same stored
members in a tight loop), and MosaicML streaming on the same samples converted to MDS.

    .venv/bin/python bench/stream_throughput.py [--panoramas 160] [--mds-python /tmp/mds-venv/bin/python]

MosaicML streaming runs from its own virtual environment (never a project dependency); pass its
interpreter with --mds-python, or it is skipped. The raw-file baseline runs with OpenCV and with Pillow
(as FG2 and CCVPE): `.venv/bin/pip install -e .[bench]`.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import subprocess
import tarfile
import time
from pathlib import Path

import numpy as np
import torch
from transformers import Dinov2Config, Dinov2Model

from bench.common import parse_args, served, synth_world
from bench.raw_baseline import raw_loader
from pipeline.prepare.job import prepare
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config
from pipeline.storage.members import decode_image_into, decode_member, image_shape
from pipeline.stream import open_stream

BATCH = 16


ALL_CORES = sorted(os.sched_getaffinity(0))


def rate(make_loader, workers: int, passes: int = 3) -> tuple[float, float]:
    """(samples/s over whole passes, samples/s after each pass's first batch).

    0 workers (one process, one thread: torch's intra-op threads too, which would otherwise fight
    over the one core in collation) runs pinned to one core, else on all cores. The second
    figure leaves out the start of each pass (DataLoader workers forking, the first shard opening),
    which an epoch of a real dataset pays once per tens of thousands of samples.
    """
    os.sched_setaffinity(0, ALL_CORES[:1] if workers == 0 else ALL_CORES)
    threads = torch.get_num_threads()
    torch.set_num_threads(1 if workers == 0 else threads)
    for _ in make_loader():  # warm-up: page cache, worker start-up
        pass
    n = steady_n = 0
    steady_s = 0.0
    start = time.perf_counter()
    for _ in range(passes):
        first = None
        for b in make_loader():
            n += len(b["key"])
            if first is None:
                first = time.perf_counter()
            else:
                steady_n += len(b["key"])
        steady_s += time.perf_counter() - first
    value = n / (time.perf_counter() - start), steady_n / steady_s
    os.sched_setaffinity(0, ALL_CORES)
    torch.set_num_threads(threads)
    return value


def stream_rows(results: dict, codec: str, name: str, url: str, fields: tuple[str, ...]) -> None:
    """Our stream on one core, with two DataLoader workers, and with two decode threads."""
    for label, workers, kw in ((name, 0, {}), (name, 2, {"num_workers": 2}),
                               (f"{name}, 2 threads", 2, {"decode_threads": 2})):
        results[(codec, label, workers)] = rate(functools.partial(
            open_stream, url, "all", fields=fields, batch_size=BATCH, **kw), workers)


def _decode_all(blobs: list[tuple[str, bytes]]) -> None:
    """What the stream does per member: images into a batch slot, arrays viewed, JSON parsed."""
    slots: dict[tuple, np.ndarray] = {}
    for ext, data in blobs:
        if ext.endswith(("jpg", "png")):
            shape = image_shape(ext, data)
            decode_image_into(ext, data, slots.setdefault(shape, np.empty(shape, np.uint8)))
        elif ext.endswith("npy"):
            torch.from_numpy(decode_member(ext, data))
        else:
            decode_member(ext, data)


def _pinned(core: int, work, part, start, done) -> None:
    os.sched_setaffinity(0, [core])
    start.wait()
    work(part)
    done.put(time.perf_counter())


def pinned_seconds(work, parts: list) -> float:
    """Wall seconds for ``work(part)`` on every part at once, one forked process pinned per core
    (the children inherit the parts, so nothing is copied to them)."""
    ctx = multiprocessing.get_context("fork")
    go, done = ctx.Barrier(len(parts) + 1), ctx.Queue()
    procs = [ctx.Process(target=_pinned, args=(ALL_CORES[i], work, part, go, done)) for i, part in enumerate(parts)]
    for proc in procs:
        proc.start()
    go.wait()
    start = time.perf_counter()
    end = max(done.get() for _ in procs)
    for proc in procs:
        proc.join()
    return end - start


def floor(shard_dirs: list[Path], exts: tuple[str, ...], cores: int = 1) -> float:
    """Decode the stored members (already in memory) in a tight loop, as the stream would: in
    this process pinned to one core, or split over ``cores`` processes pinned one per core
    (the most any loader on that many cores could decode)."""
    samples: dict[str, list[tuple[str, bytes]]] = {}
    for shard_dir in shard_dirs:
        for tar_path in sorted(shard_dir.rglob("*.tar")):
            with tarfile.open(tar_path) as tar:
                for m in tar:
                    key, _, ext = m.name.partition(".")
                    samples.setdefault(key, [])
                    if ext in exts:
                        samples[key].append((ext, tar.extractfile(m).read()))
    parts = [[b for blobs in list(samples.values())[i::cores] for b in blobs] for i in range(cores)]
    if cores == 1:
        os.sched_setaffinity(0, ALL_CORES[:1])
        start = time.perf_counter()
        _decode_all(parts[0])
        value = len(samples) / (time.perf_counter() - start)
        os.sched_setaffinity(0, ALL_CORES)
        return value
    return len(samples) / pinned_seconds(_decode_all, parts)


def main() -> None:
    args = parse_args(__doc__, 160, "/tmp/vb-bench-stream", ("--mds-python", {"default": None}))
    work = Path(args.work)
    world = synth_world(work / "world", "vigor", args.panoramas)
    model_dir = work / "dinov2-wide"
    if not model_dir.exists():
        torch.manual_seed(0)
        Dinov2Model(Dinov2Config(hidden_size=768, num_hidden_layers=1, num_attention_heads=12,
                                 intermediate_size=768, patch_size=14)).save_pretrained(model_dir)
    results = {}
    for codec in ("png", "jpg"):
        data = work / f"ds-{codec}"
        config = load_config("vigor", overrides=(f"sat.codec={codec}", "shard_size=32",
                                                 "dinov2.pano_input=[322,644]", "dinov2.sat_input=[322,322]"))
        config["dinov2"]["weights"] = str(model_dir)
        stages = ("images", "dinov2") if codec == "jpg" else ("images",)
        prepare(read_vigor(str(world)), config, data, workers=2, progress=False, stages=stages)
        url = str(data / "manifest.json")
        image_fields = ("pano", "sat", "meta")
        stream_rows(results, codec, "stream images", url, image_fields)
        image_members = ("json", "pano.jpg", f"sat.{codec}")
        results[(codec, "floor images", 0)] = floor([data / "shards" / "images"], image_members)
        results[(codec, "floor images, 2 processes", 2)] = floor([data / "shards" / "images"], image_members, 2)
        if codec == "jpg":
            stream_rows(results, codec, "stream cached features", url, ("grd_dino", "sat_dino", "meta"))
            results[(codec, "floor cached features", 0)] = floor(
                [data / "shards" / "images", data / "shards" / "dinov2"],
                ("json", "grd_dino.npy", "sat_dino.npy"))
            with served(data) as base:
                for workers in (0, 2):
                    results[(codec, "stream images over HTTP", workers)] = rate(functools.partial(
                        open_stream, f"{base}/manifest.json", "all", fields=image_fields, batch_size=BATCH,
                        num_workers=workers), workers)
        if args.mds_python:
            for workers in (0, 2):
                os.sched_setaffinity(0, ALL_CORES[:1] if workers == 0 else ALL_CORES)
                out = subprocess.run([args.mds_python, "bench/mds_reader.py",
                                      str(data / "shards" / "images"), str(work / f"mds-{codec}"),
                                      str(BATCH), str(workers)], capture_output=True, text=True, check=True)
                os.sched_setaffinity(0, ALL_CORES)
                value = float(out.stdout.strip().splitlines()[-1])
                results[(codec, "MosaicML streaming (MDS)", workers)] = value
    for decoder in ("opencv", "pil"):
        for workers in (0, 2):
            results[("raw", f"raw-file baseline, {decoder}", workers)] = rate(functools.partial(
                raw_loader, str(world), batch_size=BATCH, num_workers=workers, decoder=decoder), workers, passes=1)
    print(f"{'sat codec':<9} {'loader':<32} {'cores':>5} {'samples/s':>10} {'steady':>8}")
    for (codec, name, workers), value in results.items():
        whole, steady = value if isinstance(value, tuple) else (value, float("nan"))
        print(f"{codec:<9} {name:<32} {max(workers, 1):>5} {whole:10.1f} {steady:8.1f}")


if __name__ == "__main__":
    main()
