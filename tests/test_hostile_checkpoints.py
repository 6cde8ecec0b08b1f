"""Checkpoints are shared like datasets: a planted pickle never runs, and a run resumes only on its
own dataset unless told otherwise."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from viewbridge.checkpoint import CheckpointError, load_checkpoint

PIPELINE = str(Path(sys.executable).parent / "pipeline")
TINY = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "tiny.yaml")


class Planted:
    """Unpickling this runs ``exec``: it writes the marker file (what an attacker's code would do)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('code ran')",)


@pytest.fixture(scope="module")
def featured(featured_dataset):
    return featured_dataset


def _planted_checkpoint(path: Path, marker: Path) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": "viewbridge-checkpoint/1", "meta": "{}", "model": Planted(marker)}, path)
    return path.read_bytes()


def _one_line_refusal(run, path: Path) -> None:
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert str(path) in lines[0] and "refused" in lines[0], lines


@pytest.mark.slow
def test_planted_pickle_runs_in_no_command(featured, tmp_path):
    marker = tmp_path / "marker"
    planted = tmp_path / "planted.pt"
    _planted_checkpoint(planted, marker)
    manifest = str(featured / "manifest.json")
    predicted = str(tmp_path / "p.parquet")
    for cmd in (["predict-matches", "--cvfm", manifest, "--checkpoint", str(planted), "--out", predicted],
                ["evaluate", "--manifest", manifest, "--split", "same_area/test", "--checkpoint", str(planted),
                 "--config", TINY]):
        run = subprocess.run([PIPELINE, *cmd], capture_output=True, text=True, timeout=300)
        _one_line_refusal(run, planted)
        assert not marker.exists(), cmd
    assert not (tmp_path / "p.parquet").exists()
    # a run folder with a planted last.pt: refused, the file kept as it was, nothing written beside it
    run_dir = tmp_path / "run"
    before = _planted_checkpoint(run_dir / "last.pt", marker)
    run = subprocess.run([PIPELINE, "train", "--manifest", manifest, "--config", TINY, "--out", str(run_dir)],
                         capture_output=True, text=True, timeout=300)
    _one_line_refusal(run, run_dir / "last.pt")
    assert not marker.exists() and (run_dir / "last.pt").read_bytes() == before
    assert sorted(p.name for p in run_dir.iterdir()) == ["last.pt"]


def test_other_files_are_refused_with_one_line(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save({"model": {"w": torch.zeros(2)}}, plain)  # tensors only, but not our format
    with pytest.raises(CheckpointError, match="not a ViewBridge checkpoint"):
        load_checkpoint(plain)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(junk)


@pytest.mark.slow
def test_resume_on_another_dataset_is_refused_unless_asked(featured, tmp_path):
    manifest = featured / "manifest.json"
    other = tmp_path / "other"
    shutil.copytree(featured, other)
    (other / "manifest.json").write_text(json.dumps(json.loads(manifest.read_text()), indent=2))  # other bytes
    run_dir = tmp_path / "run"
    common = ["--config", TINY, "--set", "stream.val_split=none", "--out", str(run_dir)]
    first = subprocess.run([PIPELINE, "train", "--manifest", str(manifest), "--set", "train.max_steps=1", *common],
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    _, meta = load_checkpoint(run_dir / "last.pt")
    assert meta["dataset"]["url"] == str(manifest) and len(meta["dataset"]["sha256"]) == 64
    config_before = (run_dir / "config.json").read_text()
    second = subprocess.run([PIPELINE, "train", "--manifest", str(other / "manifest.json"), "--set",
                             "train.max_steps=2", *common], capture_output=True, text=True, timeout=300)
    lines = second.stderr.strip().splitlines()
    assert second.returncode == 1 and len(lines) == 1 and "--allow-other-dataset" in lines[0], second.stderr
    assert str(manifest) in lines[0] and (run_dir / "config.json").read_text() == config_before
    third = subprocess.run([PIPELINE, "train", "--manifest", str(other / "manifest.json"), "--set",
                            "train.max_steps=2", *common, "--allow-other-dataset"], capture_output=True, text=True,
                           timeout=300)
    assert third.returncode == 0 and "resumed" in third.stdout, third.stderr
    assert load_checkpoint(run_dir / "last.pt")[1]["step"] == 2
