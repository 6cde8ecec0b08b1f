"""The package as users install it: a wheel built from the checkout's tracked files, installed into a
fresh virtual environment, run from a folder outside the checkout."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def tracked_copy(dest: Path) -> Path:
    """The checkout's tracked files (what a clean clone holds) copied to ``dest``."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, dest / name)
    return dest


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv holding only the wheel; its dependencies come from this interpreter's
    site-packages through a .pth line added after the install (nothing is downloaded)."""
    base = tmp_path_factory.mktemp("wheel")
    source = tracked_copy(base / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(base / "dist"), str(source)], check=True, capture_output=True)
    wheel = next((base / "dist").glob("viewbridge-*.whl"))
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                   check=True, capture_output=True)
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    (Path(site) / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def clean_env(venv: Path, home: Path) -> dict[str, str]:
    """A user's environment: the venv on PATH, nothing pointing at the checkout (no PYTHONPATH)."""
    return {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(home), "VIEWBRIDGE_CACHE": str(home / "cache")}


def run(venv: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([str(venv / "bin" / "pipeline"), *args], cwd=cwd, capture_output=True, text=True,
                            env=clean_env(venv, cwd))
    assert result.returncode == 0, f"pipeline {' '.join(args)}:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.mark.slow
def test_wheel_runs_synth_prepare_verify_report_outside_the_checkout(installed, tmp_path):
    where = subprocess.run([str(installed / "bin" / "python"), "-c", "import pipeline; print(pipeline.__file__)"],
                           cwd=tmp_path, check=True, capture_output=True, text=True,
                           env=clean_env(installed, tmp_path)).stdout
    assert str(installed) in where and str(REPO) not in where  # the wheel's copy, not the checkout
    run(installed, tmp_path, "synth", "--out", "world", "--panoramas", "6", "--pano-size", "512x1024")
    run(installed, tmp_path, "prepare", "--dataset", "vigor", "--root", "world", "--out", "shards",
        "--workers", "1", "--no-progress", "--set", "source_sizes.pano=[512,1024]")
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert manifest["counts"]["written"] == 6 and manifest["config"]["pano"]["height"] == 714  # configs/vigor.yaml
    assert "6 samples" in run(installed, tmp_path, "verify", "shards/manifest.json").stdout  # the schema shipped too
    run(installed, tmp_path, "report", "shards/manifest.json", "--out", "report")
    page = (tmp_path / "report" / "report.html").read_text()
    assert all(f"<h2>{section}" in page for section in ("Counts", "Geometry", "Stages", "Samples"))
    assert len(list((tmp_path / "report").glob("thumb_*.jpg"))) == 6
    version = run(installed, tmp_path, "--version").stdout  # the wheel recorded its commit, or says unknown
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert "(viewbridge 0.1.0, commit " in version and (head[:12] in version or "commit unknown" in version)
