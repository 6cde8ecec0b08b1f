"""Cached-feature bandwidth at ViT-L/14 shapes, all in one run: the stream (fp16; int8 dequantised on
the CPU, or int8 + scales handed to the training device; local disk and HTTP from 127.0.0.1) against
the bare read-and-parse floor of the same bytes (the shard files read from the page cache, their
members parsed into arrays, in one process and in two).

    .venv/bin/python bench/feature_bandwidth.py [--panoramas 48] [--work /tmp/vb-bench-features]

Features come from `pipeline prepare --stages images,dinov2` with a random DINOv2 of ViT-L/14's width
(1024 channels, patch 14; one layer, since only the shapes matter here) at FG2's inputs: 51 x 102 panorama
tokens and 45 x 45 satellite tokens, 14.8 MB a sample in fp16. Each row reports samples/s, GB/s of
feature bytes and the shortest training step at batch 48 that the stream keeps fed (48 / samples/s).
Rates are over whole passes (shard fetches included). The cost of the device-side dequantisation is
timed separately on this CPU; on a GPU it is one fused multiply over the batch.
"""

from __future__ import annotations

import functools
import io
import tarfile
import time
from pathlib import Path

import numpy as np
import torch
from transformers import Dinov2Config, Dinov2Model

from bench.common import parse_args, served, synth_world
from bench.stream_throughput import pinned_seconds, rate
from pipeline.prepare.job import prepare
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config
from pipeline.stream import open_stream
from viewbridge.batch import batch_to

BATCH = 8
PAPER_BATCH = 48
FIELDS = ("grd_dino", "sat_dino", "meta")


def vit_l_shaped(folder: Path) -> Path:
    """A random DINOv2 with ViT-L/14's width, saved by transformers (one layer: shapes are what count)."""
    if not folder.exists():
        torch.manual_seed(0)
        Dinov2Model(Dinov2Config(hidden_size=1024, num_hidden_layers=1, num_attention_heads=16,
                                 intermediate_size=1024, patch_size=14)).save_pretrained(folder)
    return folder


def prepared(work: Path, world: Path, model: Path, dtype: str) -> Path:
    out = work / f"ds-{dtype}"
    if not (out / "manifest.json").exists():
        config = load_config("vigor", overrides=("shard_size=8", f"dinov2.dtype={dtype}", "dinov2.batch_size=2"))
        config["dinov2"]["weights"] = str(model)
        prepare(read_vigor(str(world)), config, out, workers=2, progress=False, stages=("images", "dinov2"))
    return out


def feature_bytes(data: Path) -> float:
    """Bytes of the dinov2 stage's members per sample (what the stream reads)."""
    import json

    manifest = json.loads((data / "manifest.json").read_text())
    per = manifest["bytes_per_sample"]
    return sum(v for k, v in per.items() if "dino" in k)


def read_and_parse(tars: list[Path]) -> int:
    """The floor: read each shard file whole (one copy from the page cache) and parse it without
    further copies: tar headers, then a zero-copy array view of each .npy member."""
    n = 0
    for path in tars:
        with tarfile.open(path) as tar:  # headers only: the reader seeks past the bodies
            members = tar.getmembers()
        data = memoryview(path.read_bytes())
        for m in members:
            body = data[m.offset_data:m.offset_data + m.size]
            if m.name.endswith(".npy"):
                header = io.BytesIO(body[:256])
                version = np.lib.format.read_magic(header)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(header)
                np.frombuffer(body, dtype, count=int(np.prod(shape)), offset=header.tell()).reshape(shape)
            n += m.name.endswith(".json")
    return n


def floor(data: Path, cores: int) -> float:
    """Samples/s of :func:`read_and_parse` over both tar sets, pinned one process per core."""
    tars = sorted((data / "shards").rglob("*.tar"))
    samples = read_and_parse(tars)  # warm the page cache
    return samples / pinned_seconds(read_and_parse, [tars[i::cores] for i in range(cores)])


def dequantise_seconds(url: str) -> float:
    """Seconds per sample of the device-side dequantisation, run here on the CPU (one batch)."""
    batch = next(iter(open_stream(url, "all", fields=FIELDS, batch_size=BATCH, dequantize="device")))
    start = time.perf_counter()
    batch_to(batch, "cpu")
    return (time.perf_counter() - start) / len(batch["key"])


def main() -> None:
    args = parse_args(__doc__, 48, "/tmp/vb-bench-features")
    work = Path(args.work)
    world = synth_world(work / "world", "vigor", args.panoramas)
    model = vit_l_shaped(work / "dinov2-vitl-shaped")
    rows = []
    for dtype in ("float16", "int8"):
        data = prepared(work, world, model, dtype)
        url = str(data / "manifest.json")
        mb = feature_bytes(data) / 1e6
        modes = [("cpu", "stream")] if dtype == "float16" else [("cpu", "stream, dequantise on CPU"),
                                                                 ("device", "stream, int8 + scales out")]
        for dequantize, name in modes:
            for workers in (0, 2):
                make = functools.partial(open_stream, url, "all", fields=FIELDS, batch_size=BATCH,
                                         num_workers=workers, dequantize=dequantize)
                rows.append((dtype, name, "local", workers, rate(make, workers)[0], mb))
        for cores in (1, 2):
            rows.append((dtype, "floor: read + parse", "page cache", cores, floor(data, cores), mb))
        if dtype == "int8":
            print(f"device-side dequantisation on this CPU: {dequantise_seconds(url) * 1e3:.1f} ms per sample")
        if dtype == "float16":
            with served(data) as base:
                for workers in (0, 2):
                    make = functools.partial(open_stream, f"{base}/manifest.json", "all", fields=FIELDS,
                                             batch_size=BATCH, num_workers=workers)
                    rows.append((dtype, "stream", "HTTP", workers, rate(make, workers)[0], mb))
    print(f"{'features':<8} {'loader':<30} {'source':<10} {'cores':>5} {'samples/s':>9} {'MB/sample':>9} "
          f"{'GB/s':>6} {'fed step @48':>12}")
    for dtype, name, source, workers, per_s, mb in rows:
        print(f"{dtype:<8} {name:<30} {source:<10} {max(workers, 1):>5} {per_s:9.1f} {mb:9.2f} "
              f"{per_s * mb / 1e3:6.2f} {PAPER_BATCH / per_s:10.2f} s")


if __name__ == "__main__":
    main()
