"""Servers that misbehave: a real HTTP server on 127.0.0.1 that fails, throttles, drops, cuts short
and stalls, on a script per request. Reads retry what can pass, give up on what cannot, and say so
in one line naming the URL and the status."""

import hashlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections import Counter, defaultdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline.commands.verify import verify
from pipeline.storage.remote import RemoteReadError, ShardCache, read_url
from pipeline.stream import open_stream

PIPELINE = str(Path(sys.executable).parent / "pipeline")
FAST = {"VIEWBRIDGE_RETRY_DELAY": "0.01", "VIEWBRIDGE_TIMEOUT": "1"}


class FaultyServer:
    """Serves ``root``; each path fails as its script says, one action per request, then serves
    normally. Actions: ``500`` / ``503`` / ``429`` (with Retry-After: 1), ``drop`` (close without
    answering), ``short`` (half the body under the full Content-Length), ``stall`` (half the body,
    then silence for ``stall_s``). ``always`` applies an action to every request of every path."""

    def __init__(self, root: Path, always: str | None = None, stall_s: float = 8.0):
        self.root, self.always, self.stall_s = root, always, stall_s
        self.scripts: dict[str, list[str]] = defaultdict(list)
        self.requests: Counter = Counter()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):  # noqa: N802 - http.server's name
                owner.requests[self.path] += 1
                script = owner.scripts[self.path]
                action = owner.always or (script.pop(0) if script else "ok")
                file = owner.root / urllib.parse.unquote(self.path).lstrip("/")
                if not file.is_file():
                    self.send_error(404)
                    return
                if action in ("500", "503", "429"):
                    self.send_response(int(action))
                    if action == "429":
                        self.send_header("Retry-After", "1")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                if action == "drop":
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                data = file.read_bytes()
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                if action in ("short", "stall"):
                    self.wfile.write(data[: len(data) // 2])
                    self.wfile.flush()
                    if action == "stall":
                        time.sleep(owner.stall_s)
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def fast_retries(monkeypatch):
    for k, v in FAST.items():
        monkeypatch.setenv(k, v)


@pytest.fixture
def served(tmp_path):
    servers = []

    def start(root: Path, **kw) -> FaultyServer:
        servers.append(FaultyServer(root, **kw))
        return servers[-1]

    yield start
    for s in servers:
        s.close()


def test_every_transient_fault_is_retried_and_retry_after_honoured(tmp_path, served, fast_retries):
    data = bytes(range(256)) * 4096  # 1 MiB
    (tmp_path / "blob.bin").write_bytes(data)
    server = served(tmp_path)
    server.scripts["/blob.bin"] = ["500", "drop", "short", "stall"]
    assert read_url(f"{server.url}/blob.bin", max_bytes=len(data)) == data
    assert server.requests["/blob.bin"] == 5
    server.scripts["/blob.bin"] = ["429"]
    start = time.perf_counter()
    assert read_url(f"{server.url}/blob.bin") == data
    assert time.perf_counter() - start >= 0.9  # waited the server's Retry-After: 1, not the 0.01 s backoff


def test_a_server_that_keeps_failing_gives_one_line_naming_url_and_status(small_dataset, served, fast_retries):
    server = served(small_dataset, always="503")
    with pytest.raises(RemoteReadError, match=r"manifest\.json: failed after 5 attempts: HTTP 503"):
        read_url(f"{server.url}/manifest.json")
    run = subprocess.run([PIPELINE, "verify", f"{server.url}/manifest.json"], capture_output=True, text=True,
                         timeout=120, env={**os.environ, **FAST})
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert f"{server.url}/manifest.json" in lines[0] and "503" in lines[0]


def test_a_stalled_body_is_abandoned_after_the_read_timeout(tmp_path, served, fast_retries, monkeypatch):
    (tmp_path / "blob.bin").write_bytes(b"x" * 100_000)
    server = served(tmp_path, always="stall", stall_s=30)
    monkeypatch.setenv("VIEWBRIDGE_RETRIES", "2")
    start = time.perf_counter()
    with pytest.raises(RemoteReadError, match="blob.bin: failed after 2 attempts"):
        read_url(f"{server.url}/blob.bin")
    assert time.perf_counter() - start < 15  # two tries of a 1 s read timeout, not 2 x 30 s


def test_verify_and_the_stream_ride_out_a_failing_first_request_per_file(small_dataset, served, fast_retries,
                                                                          tmp_path):
    server = served(small_dataset)
    files = [p for p in small_dataset.rglob("*") if p.is_file() and not p.name.startswith(".")]
    actions = ("500", "429", "drop", "short")
    for i, p in enumerate(sorted(files)):
        server.scripts["/" + str(p.relative_to(small_dataset))] = [actions[i % len(actions)]]
    report = verify(f"{server.url}/manifest.json")
    assert report.ok, report.problems
    for p in files:
        server.scripts["/" + str(p.relative_to(small_dataset))] = ["500"]
    loader = open_stream(f"{server.url}/manifest.json", split="all", fields=("meta",), batch_size=4, shuffle=False,
                         cache_dir=str(tmp_path / "cache"))
    keys = Counter(k for b in loader for k in b["key"])
    written = json.loads((small_dataset / "manifest.json").read_text())["counts"]["written"]
    assert len(keys) == written and set(keys.values()) == {1}


def _shards(dataset: Path) -> list[dict]:
    return json.loads((dataset / "manifest.json").read_text())["shards"]


def test_a_cached_shard_changed_in_place_is_fetched_again(small_dataset, served, tmp_path):
    shard = _shards(small_dataset)[0]
    server = served(small_dataset)
    cache = ShardCache(tmp_path / "cache")
    path = cache.get(f"{server.url}/{shard['url']}", shard["sha256"], shard["bytes"])
    data = bytearray(path.read_bytes())
    data[600] ^= 0xFF  # one flipped byte: same size
    path.write_bytes(bytes(data))
    again = ShardCache(tmp_path / "cache").get(f"{server.url}/{shard['url']}", shard["sha256"], shard["bytes"])
    assert hashlib.sha256(again.read_bytes()).hexdigest() == shard["sha256"]
    assert server.requests["/" + shard["url"]] == 2


def _source_with_one_served_panorama(world: Path, server: FaultyServer):
    """The world's source index with one sample's panorama read from ``server`` (which serves the
    world folder): the injected source file. Returns (index, that sample's key, its URL path)."""
    from pipeline.prepare.sources.vigor import read_vigor
    from tests.conftest import small_config

    config = small_config()
    source = read_vigor(str(world), config["labels"], config["semi_positives"], config["val_fraction"],
                        config["split_seed"])
    sample = sorted(source.samples, key=lambda s: s.key)[5]
    path = "/" + str(Path(sample.pano_path).relative_to(world))
    sample.pano_path = server.url + urllib.parse.quote(path)
    return source, config, sample.key, urllib.parse.quote(path)


@pytest.mark.slow
def test_a_source_read_that_fails_is_retried_and_a_rerun_writes_what_stayed_quarantined(
        vigor_world, served, fast_retries, monkeypatch, tmp_path):
    from pipeline.prepare.job import prepare
    from tests.conftest import shard_bytes

    server = served(vigor_world)
    source, config, key, path = _source_with_one_served_panorama(vigor_world, server)
    server.scripts[path] = ["503"]  # fails once: the job's retry reads it
    once = prepare(source, config, tmp_path / "once", workers=1, progress=False)
    assert once.counts["quarantined"] == 0 and server.requests[path] == 2

    monkeypatch.setenv("VIEWBRIDGE_RETRIES", "2")
    out = tmp_path / "rerun"
    server.scripts[path] = ["503"] * 2  # outlasts the retries of the first run
    first = prepare(source, config, out, workers=1, progress=False)
    assert first.by_reason == {"read_error": 1}
    before = {name: ((out / name).stat().st_mtime_ns, data) for name, data in shard_bytes(out).items()}
    second = prepare(source, config, out, workers=1, progress=False)  # the server answers now
    assert second.counts["quarantined"] == 0 and second.shards_done == 1
    after = shard_bytes(out)
    changed = [name for name in after if before.get(name, (0, b""))[1] != after[name]]
    assert len(changed) == 1
    index = pq.read_table(out / "index.parquet").to_pylist()
    assert [r["shard"] for r in index if r["key"] == key] == changed
    kept = [name for name in after if name not in changed]
    assert all((out / name).stat().st_mtime_ns == before[name][0] for name in kept)  # untouched, not rewritten
    assert shard_bytes(out) == shard_bytes(tmp_path / "once")  # as if it had never failed
