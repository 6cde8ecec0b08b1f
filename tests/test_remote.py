"""Shards shared across machines: HTTP and S3-compatible servers on 127.0.0.1, a bounded cache."""

import functools
import subprocess
import sys
import threading
from collections import Counter
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline.commands.verify import verify
from pipeline.stream import open_stream

PIPELINE = str(Path(sys.executable).parent / "pipeline")


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def dataset(small_dataset):
    return small_dataset


@pytest.fixture
def http_url(dataset):
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(dataset)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_large_files_over_a_server_without_range_requests(tmp_path):
    """python -m http.server ignores Range: shards larger than fsspec's 5 MB block still arrive whole,
    and a capped read stops after the cap."""
    from pipeline.storage.remote import read_url

    data = bytes(range(256)) * (12 << 12)  # 12 MiB
    (tmp_path / "big.tar").write_bytes(data)
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(tmp_path)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/big.tar"
        assert read_url(url, max_bytes=len(data)) == data
        assert read_url(url, max_bytes=1000) == data[:1001]
    finally:
        server.shutdown()


def _keys(loader):
    return Counter(k for b in loader for k in b["key"])


def test_stream_from_http_equals_local(dataset, http_url):
    local = _keys(open_stream(str(dataset / "manifest.json"), "same_area/train", batch_size=4))
    remote = _keys(open_stream(f"{http_url}/manifest.json", "same_area/train", batch_size=4,
                               num_workers=2))
    assert remote == local and set(remote.values()) == {1}
    report = verify(f"{http_url}/manifest.json")
    assert report.ok and report.samples == 32


def test_cache_fills_verified_and_respects_its_bound(dataset, http_url, tmp_path):
    cache = tmp_path / "cache"
    first = _keys(open_stream(f"{http_url}/manifest.json", "same_area/test", cache_dir=str(cache)))
    files = sorted(cache.glob("*.tar"))
    assert files and first == _keys(open_stream(f"{http_url}/manifest.json", "same_area/test",
                                                cache_dir=str(cache)))
    biggest = max(f.stat().st_size for f in files)
    small = tmp_path / "small"
    _keys(open_stream(f"{http_url}/manifest.json", "same_area/test", cache_dir=str(small),
                      cache_bytes=biggest))
    assert sum(f.stat().st_size for f in small.glob("*.tar")) <= biggest


@pytest.fixture
def s3(monkeypatch):
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://{host}:{port}"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    import fsspec

    fsspec.filesystem("s3", skip_instance_cache=True).mkdir("vigor-bucket")
    yield env
    server.stop()


@pytest.mark.slow
def test_publish_to_s3_then_stream_and_verify(dataset, s3):
    import os

    run = subprocess.run([PIPELINE, "publish", str(dataset / "manifest.json"), "--to",
                          "s3://vigor-bucket/vigor-v1/"], capture_output=True, text=True,
                         env={**os.environ, **s3}, timeout=300)
    assert run.returncode == 0, run.stderr
    url = "s3://vigor-bucket/vigor-v1/manifest.json"
    expected = {r["key"] for r in pq.read_table(dataset / "index.parquet").to_pylist()
                if r["cross_area"] == "test"}
    assert set(_keys(open_stream(url, "cross_area/test", batch_size=5))) == expected
    run = subprocess.run([PIPELINE, "verify", url], capture_output=True, text=True,
                         env={**os.environ, **s3}, timeout=300)
    assert run.returncode == 0 and "OK" in run.stdout, run.stderr
