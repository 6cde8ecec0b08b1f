"""Shard reads over HTTP from 127.0.0.1, side by side in one run: ``pipeline.storage.remote.read_url`` (the
standard library's client under the network policy: timeout, retries, short-body check), the fsspec /
aiohttp streamed read it replaced (``block_size=0``, as before issue 23), and the same files from local
disk (the floor). Files of random bytes, read whole, as the stream fetches a shard.

    .venv/bin/python -m bench.http_reads [--files 12] [--mb 16] [--rounds 3] [--work /tmp/vb-bench-http]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import fsspec

from bench.common import served
from pipeline.storage.remote import read_url


def fsspec_read(url: str) -> bytes:
    with fsspec.open(url, "rb", block_size=0) as f:
        return f.read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=12)
    parser.add_argument("--mb", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--work", default="/tmp/vb-bench-http")
    args = parser.parse_args()
    folder = Path(args.work)
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"shard-{i:03d}.tar" for i in range(args.files)]
    for name in names:
        if not (folder / name).is_file() or (folder / name).stat().st_size != args.mb << 20:
            (folder / name).write_bytes(os.urandom(args.mb << 20))
    total_mb = args.files * args.mb
    with served(folder) as base:
        readers = {"local read_url (floor)": lambda n: read_url(str(folder / n)),
                   "HTTP read_url (stdlib, now)": lambda n: read_url(f"{base}/{n}"),
                   "HTTP fsspec block_size=0 (before)": lambda n: fsspec_read(f"{base}/{n}")}
        for read in readers.values():  # warm the page cache and the connection pools
            read(names[0])
        best = {k: float("inf") for k in readers}
        for _ in range(args.rounds):  # interleaved, so drift on a shared machine hits every reader alike
            for label, read in readers.items():
                start = time.perf_counter()
                for name in names:
                    assert len(read(name)) == args.mb << 20
                best[label] = min(best[label], time.perf_counter() - start)
    floor = total_mb / best["local read_url (floor)"]
    print(f"{args.files} files x {args.mb} MB, best of {args.rounds} rounds")
    print("| reader | MB/s | vs local | vs fsspec |")
    print("|---|---|---|---|")
    before = total_mb / best["HTTP fsspec block_size=0 (before)"]
    for label, seconds in best.items():
        rate = total_mb / seconds
        print(f"| {label} | {rate:.0f} | {rate / floor:.2f} | {rate / before:.2f} |")


if __name__ == "__main__":
    main()
