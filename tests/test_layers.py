"""The import layers in pyproject.toml ([tool.importlinter]) hold: no upward import, no cycle, and
viewbridge never imports pipeline; the check fails on a tree that breaks them."""

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = str(Path(sys.executable).parent / "lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([LINT, "--config", str(root / "pyproject.toml"), "--no-cache"], capture_output=True,
                          text=True, timeout=300, cwd=root, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})


def test_the_layer_contracts_are_kept():
    run = _lint(REPO)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "3 kept, 0 broken" in run.stdout


def test_an_upward_import_and_a_cycle_break_them(tmp_path):
    for name in ("pipeline", "viewbridge"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "_data"))
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    records = tmp_path / "pipeline" / "records.py"
    records.write_text(records.read_text() + "\n\ndef _late():\n    from pipeline import jobs  # noqa\n")
    geometry = tmp_path / "viewbridge" / "geometry.py"
    geometry.write_text(geometry.read_text() + "\n\ndef _late():\n    from pipeline import remote  # noqa\n")
    run = _lint(tmp_path)
    assert run.returncode == 1
    assert "pipeline.records -> pipeline.jobs" in run.stdout and "viewbridge.geometry -> pipeline.remote" in run.stdout
