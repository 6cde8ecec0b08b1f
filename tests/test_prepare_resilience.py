
"""A killed worker or a killed job never changes the result; committed shards are kept."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from dask.distributed import Client

from tests.conftest import run_prepare, shard_bytes, small_config

# Full-size outputs and one sample per shard make the job long enough to interrupt.
SLOW = ("shard_size=1",)


def _markers(out: Path) -> list[Path]:
    return sorted((out / "_commits").rglob("*.json")) if (out / "_commits").exists() else []


def _wait_for(predicate, timeout=120.0, step=0.01):
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return True
        time.sleep(step)
    return False


@pytest.mark.slow
def test_worker_sigkill_mid_job_gives_identical_shards(vigor_world, dask_cluster, tmp_path):
    config = small_config(*SLOW, "pano.height=714", "pano.width=1428", "sat.size=630",
                          "sat.gsd=0.12")
    reference = tmp_path / "reference"
    run_prepare(vigor_world, reference, config, scheduler=dask_cluster)
    with Client(dask_cluster) as client:
        pids = list(client.run(os.getpid).values())
    out = tmp_path / "disturbed"
    result = {}
    job = threading.Thread(target=lambda: result.update(
        r=run_prepare(vigor_world, out, config, scheduler=dask_cluster)))
    job.start()
    assert _wait_for(lambda: len(_markers(out)) >= 2)
    done_before_kill = len(_markers(out))
    os.kill(pids[0], signal.SIGKILL)
    job.join(timeout=300)
    assert done_before_kill < 32, "the job finished before the worker was killed"
    assert result["r"].counts["written"] == 32
    assert shard_bytes(out) == shard_bytes(reference)


@pytest.mark.slow
def test_interrupted_job_resumes_without_rewriting_committed_shards(vigor_world, tmp_path):
    config = ("--set", "shard_size=1")
    out = tmp_path / "out"
    cmd = [str(Path(sys.executable).parent / "pipeline"), "prepare", "--dataset", "vigor",
           "--root", str(vigor_world), "--out", str(out), "--workers", "2", "--no-progress", *config]
    job = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    assert _wait_for(lambda: len(_markers(out)) >= 3, timeout=180)
    os.killpg(job.pid, signal.SIGKILL)
    job.wait()
    committed = _markers(out)
    assert 0 < len(committed) < 32, "the job finished before it was interrupted"
    assert not (out / "manifest.json").exists()
    tars = [out / json.loads(m.read_text())["shard"] for m in committed]
    before = {t: (t.stat().st_ino, t.stat().st_mtime_ns) for t in tars}
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(committed)} kept from an earlier run" in rerun.stdout
    assert {t: (t.stat().st_ino, t.stat().st_mtime_ns) for t in tars} == before
    reference = tmp_path / "reference"
    subprocess.run([*cmd[:7], str(reference), *cmd[8:]], check=True, capture_output=True)
    assert shard_bytes(out) == shard_bytes(reference)
    assert not list(out.rglob(".*.vbtmp-*"))
