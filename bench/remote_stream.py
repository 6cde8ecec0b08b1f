"""Remote reading against local reading, side by side in one run: the ViT-L-shaped feature stream
(fp16, 14.8 MB a sample) from local disk, over HTTP from 127.0.0.1 (`python -m http.server`) and from
an S3 test server (moto on 127.0.0.1), each with a cold shard cache, for this code and for an older
commit (``--before REV``, checked out into a temporary worktree and run the same way).

    .venv/bin/python -m bench.remote_stream [--panoramas 48] [--work /tmp/vb-bench-features] [--before REV]

Each measurement runs in a fresh process (0 DataLoader workers, the prefetch thread free to use the second
core): samples/s over the whole pass (shard fetches, verification and the first batch included) and the
time to the first batch. "local" is timed after one pass (its shards verified and stamped, as from the
second epoch on); "local, first read" hashes every shard on the way; "cold" remote passes start with an
empty cache (a first epoch), "cached" ones are timed after a first pass (the shards in the cache, verified).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import parse_args, served, synth_world
from bench.feature_bandwidth import FIELDS, prepared, vit_l_shaped

REPO = Path(__file__).resolve().parents[1]
PASS = """
import json, os, sys, time
import torch
from pipeline.stream import open_stream
def once():
    start = time.perf_counter(); first = None; n = 0
    for b in open_stream(sys.argv[1], "all", fields=tuple(sys.argv[2].split(",")), batch_size=8, shuffle=False,
                         cache_dir=sys.argv[3] or None):
        n += len(b["key"])
        first = first or time.perf_counter() - start
    return {"samples": n, "seconds": time.perf_counter() - start, "first_batch_s": first}
if sys.argv[4] == "warm":
    once()  # local shards verified (stamped) once, as after a first epoch
print(json.dumps(once()))
"""


def one_pass(code: Path, url: str, env: dict, warm: bool, cache_dir: bool = True) -> dict:
    """One pass in a fresh process running the code at ``code``, with a fresh cache folder: cold (every
    shard fetched or hashed on the way) or ``warm`` (timed after a first pass)."""
    with tempfile.TemporaryDirectory() as cache:
        run = subprocess.run([sys.executable, "-c", PASS, url, ",".join(FIELDS), cache if cache_dir else "",
                              "warm" if warm else "cold"],
                             capture_output=True, text=True, check=True,
                             env={**os.environ, **env, "PYTHONPATH": str(code), "VIEWBRIDGE_CACHE": cache})
    return json.loads(run.stdout)


def s3_server(data: Path) -> tuple[object, dict, str]:
    """A moto S3 server on 127.0.0.1 holding ``data`` under s3://bench/ds/; (server, env, manifest URL)."""
    import fsspec
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://{host}:{port}"}
    os.environ.update(env)
    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    fs.mkdir("bench")
    fs.put(str(data), "bench/ds", recursive=True)
    return server, env, "s3://bench/ds/manifest.json"


def main() -> None:
    args = parse_args(__doc__, 48, "/tmp/vb-bench-features", ("--before", {"default": None}))
    work = Path(args.work)
    world = synth_world(work / "world", "vigor", args.panoramas)
    data = prepared(work, world, vit_l_shaped(work / "dinov2-vitl-shaped"), "float16")
    codes = {"now": REPO}
    if args.before:
        old = work / f"before-{args.before}"
        if not old.exists():
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(old), args.before], check=True)
        codes[f"before ({args.before})"] = old
    server, s3_env, s3_url = s3_server(data)
    rows = []
    try:
        with served(data) as base:
            sources = {"local": (str(data / "manifest.json"), {}, True),
                       "local, first read": (str(data / "manifest.json"), {}, False),
                       "HTTP, cold": (f"{base}/manifest.json", {}, False), "S3 (moto), cold": (s3_url, s3_env, False),
                       "HTTP, cached": (f"{base}/manifest.json", {}, True), "S3 (moto), cached": (s3_url, s3_env, True),
                       "HTTP, 2nd pass, no cache_dir": (f"{base}/manifest.json", {}, True)}
            for code_name, code in codes.items():
                for source, (url, env, warm) in sources.items():
                    runs = [one_pass(code, url, env, warm, "no cache_dir" not in source) for _ in range(2)]
                    rows.append((code_name, source, max(runs, key=lambda r: r["samples"] / r["seconds"])))
    finally:
        server.stop()
    mb = sum(v for k, v in json.loads((data / "manifest.json").read_text())["bytes_per_sample"].items() if "dino" in k)
    print(f"{mb / 1e6:.2f} MB of features a sample")
    print(f"{'code':<22} {'source':<28} {'samples/s':>9} {'of local':>8} {'first batch':>11}")
    for code_name, source, r in rows:
        local = next(x for c, s, x in rows if c == code_name and s == "local")
        per_s, local_per_s = r["samples"] / r["seconds"], local["samples"] / local["seconds"]
        print(f"{code_name:<22} {source:<28} {per_s:9.1f} {per_s / local_per_s:8.2f} {r['first_batch_s']:10.2f} s")


if __name__ == "__main__":
    main()
