"""`verify` names the first bad shard; `inspect` draws a sample."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from pipeline.commands.verify import verify
from pipeline.storage.manifest import load_manifest
from pipeline.storage.remote import UnsafeManifestError

PIPELINE = str(Path(sys.executable).parent / "pipeline")


@pytest.fixture(scope="module")
def dataset(small_dataset):
    return small_dataset


def test_clean_dataset_verifies(dataset):
    run = subprocess.run([PIPELINE, "verify", str(dataset / "manifest.json")], capture_output=True,
                         text=True)
    assert run.returncode == 0 and "OK" in run.stdout


def test_flipped_byte_is_caught_and_named(dataset_copy):
    shard = json.loads((dataset_copy / "manifest.json").read_text())["shards"][3]["url"]
    path = dataset_copy / shard
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))
    report = verify(str(dataset_copy / "manifest.json"))
    assert not report.ok and shard in report.problems[0] and "sha256" in report.problems[0]
    run = subprocess.run([PIPELINE, "verify", str(dataset_copy / "manifest.json")], capture_output=True,
                         text=True)
    assert run.returncode == 1 and shard in run.stderr


def test_truncated_shard_is_caught(dataset_copy):
    shard = json.loads((dataset_copy / "manifest.json").read_text())["shards"][0]["url"]
    path = dataset_copy / shard
    path.write_bytes(path.read_bytes()[:1000])
    report = verify(str(dataset_copy / "manifest.json"))
    assert not report.ok and shard in report.problems[0] and "bytes" in report.problems[0]


def test_manifest_refuses_pipe_and_escaping_urls(dataset_copy):
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    for bad in ("pipe:curl http://x/a.tar", "../elsewhere/a.tar", "/etc/a.tar"):
        manifest["shards"][0]["url"] = bad
        (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(UnsafeManifestError, match="refused"):
            load_manifest(str(dataset_copy / "manifest.json"))


def test_inspect_draws_the_sample(dataset, tmp_path):
    png = tmp_path / "sample.png"
    run = subprocess.run([PIPELINE, "inspect", str(dataset / "manifest.json"), "--out", str(png)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    image = cv2.imread(str(png))
    assert image.shape[1] >= 256 and image.shape[0] > 128 + 128
    missing = subprocess.run([PIPELINE, "inspect", str(dataset / "manifest.json"), "--key", "nope",
                              "--out", str(png)], capture_output=True, text=True)
    assert missing.returncode == 1 and "'nope' is not in" in missing.stderr
