"""`prepare --dry-run`: the plan names what is missing, counts exactly, and its bytes are right."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.commands.preflight import preflight
from pipeline.model_stages import model_stage
from pipeline.prepare.sources.vigor import read_vigor
from tests.conftest import small_config

PIPELINE = str(Path(sys.executable).parent / "pipeline")


def test_dry_run_on_a_partial_download_names_what_is_missing(world_copy, tmp_path):
    panos = sorted((world_copy / "NewYork" / "panorama").iterdir())[:2]
    for p in panos:
        p.unlink()
    out = tmp_path / "out"
    run = subprocess.run([PIPELINE, "prepare", "--dataset", "vigor", "--root", str(world_copy), "--out", str(out),
                          "--dry-run", "--set", "pano.height=128", "--set", "pano.width=256", "--set", "sat.size=128",
                          "--set", "sat.gsd=0.6", "--set", "shard_size=3"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert not out.exists()  # nothing written
    assert "samples: 30 of 32 inputs" in run.stdout and "missing_file 2" in run.stdout
    for p in panos:
        assert p.name in run.stdout
    index = read_vigor(str(world_copy))
    roles = [s.roles["same_area"] for s in index.samples]
    assert f"same_area/test {roles.count('test')}," in run.stdout


def test_byte_estimate_is_within_ten_percent_of_the_written_shards(vigor_world, small_dataset):
    config = small_config()
    source = read_vigor(str(vigor_world), config["labels"])
    plan = preflight(source, config, ("images",), workers=2)
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    written = sum(s["bytes"] for s in manifest["shards"] if s["stage"] == "images")
    assert plan["bytes_total"] == pytest.approx(written, rel=0.10), (plan["bytes_total"], written)


def test_feature_bytes_follow_the_configured_sizes():
    from pipeline.settings.config import load_config

    config = load_config("vigor")  # FG2's ViT-L/14 sizes: 51 x 102 and 45 x 45 tokens of 1024 channels
    fp16, _ = model_stage("dinov2").stored_bytes(config)
    assert fp16 == pytest.approx((51 * 102 + 45 * 45) * 1024 * 2, rel=0.01)  # about 14.8 MB
    config["dinov2"]["dtype"] = "int8"
    int8, _ = model_stage("dinov2").stored_bytes(config)
    assert int8 == pytest.approx(fp16 / 2, rel=0.01)
