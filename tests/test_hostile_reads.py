"""Manifests and servers that lie: escapes after decoding, endless bodies, symlinks out of the
dataset, malformed JSON; each is a one-line error and no byte is read outside the dataset."""

import functools
import json
import os
import shutil
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from pipeline.commands.verify import verify
from pipeline.storage.manifest import ManifestError, load_manifest
from pipeline.storage.remote import ShardChecksumError, UnsafeManifestError, fetch_verified
from pipeline.stream import StreamError, open_stream


class _Logged(SimpleHTTPRequestHandler):
    requests: list[str] = []

    def log_message(self, *args):
        pass

    def do_GET(self):
        _Logged.requests.append(self.path)
        if self.path.startswith("/endless"):
            self.send_response(200)
            self.end_headers()
            try:
                for _ in range(4096):  # 256 MB unless the client stops reading
                    self.wfile.write(b"\0" * (1 << 16))
            except (BrokenPipeError, ConnectionResetError):
                pass
            return
        super().do_GET()


@pytest.fixture
def served(small_dataset, tmp_path):
    """A copy of the dataset in <root>/data with a secret beside it, served over HTTP."""
    root = tmp_path / "www"
    shutil.copytree(small_dataset, root / "data")
    (root / "secret.tar").write_bytes(b"secret")
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Logged, directory=str(root)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    _Logged.requests.clear()
    yield root, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def _rewrite(manifest_path, url: str) -> None:
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][0]["url"] = url
    manifest_path.write_text(json.dumps(manifest))


@pytest.mark.parametrize("escape", ["%2e%2e/secret.tar", "%252e%252e/secret.tar", "shards/%2E%2E/%2e%2e/../secret.tar",
                                    "..%2fsecret.tar", "..\\secret.tar", "%2fetc/passwd", "file:%2f%2fetc/passwd"])
def test_percent_encoded_escapes_are_refused_before_any_request(served, escape):
    root, base = served
    _rewrite(root / "data" / "manifest.json", escape)
    with pytest.raises(UnsafeManifestError, match="refused"):
        load_manifest(f"{base}/data/manifest.json")
    with pytest.raises(UnsafeManifestError, match="refused"):
        open_stream(f"{base}/data/manifest.json", "all", batch_size=4).__iter__().__next__()
    assert not any("secret" in r or "etc" in r for r in _Logged.requests), _Logged.requests


def test_an_endless_body_is_read_only_to_the_listed_size(served):
    _, base = served
    with pytest.raises(ShardChecksumError, match="more than the 1000 bytes"):
        fetch_verified(f"{base}/endless", "0" * 64, 1000)


def test_symlinks_out_of_the_dataset_are_refused(small_dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(small_dataset, data)
    manifest = json.loads((data / "manifest.json").read_text())
    first = data / manifest["shards"][0]["url"]
    first.unlink()
    os.symlink("/dev/zero", first)  # an endless device behind a shard name
    with pytest.raises(UnsafeManifestError, match="outside the dataset folder"):
        list(open_stream(str(data / "manifest.json"), "all", batch_size=4, shuffle=False))
    report = verify(str(data / "manifest.json"))
    assert not report.ok and "outside the dataset folder" in report.problems[0]


@pytest.mark.parametrize("content, expected", [
    ("[1, 2, 3]", "schema violation"),
    ('{"shards": [7]}', "schema violation"),
    ("[" * 100000 + "]" * 100000, "not valid JSON"),
    ("\xff\xfe garbage", "not valid JSON"),
])
def test_malformed_manifests_are_one_line_errors(tmp_path, content, expected):
    path = tmp_path / "manifest.json"
    path.write_bytes(content.encode("utf-8", "surrogateescape") if isinstance(content, str) else content)
    with pytest.raises(ManifestError, match=expected) as err:
        load_manifest(str(path))
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_folder_named_like_a_manifest_is_a_one_line_error_without_retries(tmp_path):
    (tmp_path / "manifest.json").mkdir()
    start = time.perf_counter()
    with pytest.raises(ManifestError, match="manifest could not be read"):
        load_manifest(str(tmp_path / "manifest.json"))
    assert time.perf_counter() - start < 1.0  # not retried: three backoffs would take 1.4 s


def test_missing_index_is_a_clear_error(small_dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(small_dataset, data)
    (data / "index.parquet").unlink()
    report = verify(str(data / "manifest.json"))
    assert not report.ok and "index.parquet" in report.problems[0]


@pytest.mark.parametrize("kwargs, allowed", [
    ({"rank": 2, "world_size": 2}, "0 <= rank < world_size"), ({"rank": -1, "world_size": 2}, "0 <= rank"),
    ({"rank": 0, "world_size": 0}, "0 <= rank < world_size"), ({"batch_size": 0}, "integer >= 1"),
    ({"batch_size": 2.5}, "integer >= 1"), ({"verify": "sometimes"}, "'once' or 'always'"),
    ({"orientation": "nan"}, "degrees in"), ({"orientation": "400"}, "degrees in"),
    ({"decode_threads": -1}, "integer >= 1"),
])
def test_stream_arguments_say_what_is_allowed(small_dataset, kwargs, allowed):
    with pytest.raises(StreamError, match=allowed):
        open_stream(str(small_dataset / "manifest.json"), "all", **kwargs)


@pytest.mark.slow
def test_endless_inputs_behind_file_names_are_refused(world_copy, tmp_path):
    """A panorama that is an endless device, and one that is a FIFO (opening it would wait for a
    writer for ever), are quarantined (not_a_file) before a byte is read, and the job completes; a
    manifest that is a device is a one-line error."""
    import pyarrow.parquet as pq

    from tests.conftest import run_prepare

    device, fifo = sorted((world_copy / "Chicago" / "panorama").iterdir())[:2]
    for p in (device, fifo):
        p.unlink()
    os.symlink("/dev/zero", device)
    os.mkfifo(fifo)
    result = run_prepare(world_copy, tmp_path / "out")
    rows = sorted(pq.read_table(tmp_path / "out" / "quarantine.parquet").to_pylist(), key=lambda r: r["detail"])
    assert [r["reason"] for r in rows] == ["not_a_file"] * 2
    assert device.name in rows[0]["detail"] and fifo.name in rows[1]["detail"]
    assert result.counts["written"] == 30 and result.manifest_path is not None
    os.symlink("/dev/zero", tmp_path / "manifest.json")
    with pytest.raises(ManifestError, match="not a regular file"):
        load_manifest(str(tmp_path / "manifest.json"))


def test_each_reader_fetches_the_manifest_and_the_index_once(served, tmp_path):
    """Over HTTP, `pipeline inspect`, the report, verify and the trainer's sample plot open
    the dataset once: one GET of manifest.json, at most one of index.parquet."""
    import subprocess
    import sys

    import pyarrow.parquet as pq

    from pipeline.commands.report import build_report
    from pipeline.commands.training import plot_samples
    from pipeline.storage.dataset import open_dataset

    root, base = served
    url = f"{base}/data/manifest.json"
    keys = pq.read_table(root / "data" / "index.parquet", columns=["key"])["key"].to_pylist()[:4]
    records = [{"key": k, "true_east": 0.0, "true_north": 0.0, "true_yaw": 0.0, "pred_east": 1.0,
                "pred_north": 1.0, "pred_yaw": 10.0, "loc_err_m": 1.4} for k in keys]
    cli = str(Path(sys.executable).parent / "pipeline")
    readers = {
        "inspect": lambda: subprocess.run([cli, "inspect", url, "--key", keys[1], "--out", str(tmp_path / "k.png")],
                                          check=True, capture_output=True),
        "report": lambda: build_report(url, tmp_path / "report", thumbnails=3),
        "verify": lambda: verify(url),
        "plot": lambda: plot_samples(records, open_dataset(url), str(tmp_path / "samples.png")),
    }
    for name, read in readers.items():
        _Logged.requests.clear()
        read()
        assert _Logged.requests.count("/data/manifest.json") == 1, (name, _Logged.requests)
        assert _Logged.requests.count("/data/index.parquet") <= 1, (name, _Logged.requests)
