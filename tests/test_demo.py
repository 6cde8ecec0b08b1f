"""The README's first command: `pipeline demo` runs the main job end to end."""

import subprocess
import sys
from pathlib import Path

import cv2
import pytest

PIPELINE = str(Path(sys.executable).parent / "pipeline")


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    run = subprocess.run([PIPELINE, "demo", "--out", str(tmp_path), "--panoramas", "16"], capture_output=True,
                         text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in ("vigor_shards/manifest.json", "cvfm/manifest.json", "run/last.pt", "run/loss.png",
                 "cvfm_matches.parquet"):
        assert (tmp_path / name).is_file(), name
    for png in ("vigor_sample.png", "cvfm_sample.png"):
        assert cv2.imread(str(tmp_path / png)) is not None
    assert run.stdout.count("verify OK") == 2 and "loc mean" in run.stdout
    assert "unknown  no     solve  pixel" in run.stdout  # rotated rows: DINOv2 on the rolled pixels
    assert "<=15px" in run.stdout and "tiny" in run.stdout  # CVFM Tab. 3 from the VIGOR-trained model
