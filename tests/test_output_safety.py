"""An output folder belongs to one job and one dataset; what a rerun keeps is what was committed."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline.commands.verify import verify
from pipeline.storage.output_guard import LOCK_NAME, OWNER_MARKER, ForeignFolderError, OutputBusyError, claim_output
from tests.conftest import run_prepare, shard_bytes, small_config

PIPELINE = str(Path(sys.executable).parent / "pipeline")


def _cmd(world: Path, out: Path, *overrides: str) -> list[str]:
    return [PIPELINE, "prepare", "--dataset", "vigor", "--root", str(world), "--out", str(out), "--workers", "1",
            "--no-progress", *(a for o in overrides for a in ("--set", o))]


@pytest.mark.slow
def test_second_job_on_one_folder_is_refused_while_the_first_completes(vigor_world, tmp_path):
    out = tmp_path / "out"
    first = subprocess.Popen(_cmd(vigor_world, out, "shard_size=1"), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / LOCK_NAME).exists() and time.time() < deadline:
        time.sleep(0.01)
    holder = json.loads((out / LOCK_NAME).read_text())
    assert holder["pid"] == first.pid
    os.kill(first.pid, signal.SIGSTOP)  # the first job is certainly still running while the second starts
    try:
        second = subprocess.run(_cmd(vigor_world, out, "shard_size=2"), capture_output=True, text=True, timeout=300)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert second.returncode == 1 and f"pid {first.pid}" in second.stderr and "another prepare job" in second.stderr
    stdout, stderr = first.communicate(timeout=600)
    assert first.returncode == 0, stderr
    assert not (out / LOCK_NAME).exists()
    report = verify(str(out / "manifest.json"))
    assert report.ok and report.samples == 32


@pytest.mark.slow
def test_stale_or_garbage_locks_are_taken_over(vigor_world, tmp_path):
    out = tmp_path / "out"
    claim_output(out, "prepare")  # a folder of ours whose job died
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (out / LOCK_NAME).write_text(json.dumps({"host": os.uname().nodename, "pid": int(dead.stdout), "started": "x"}))
    assert run_prepare(vigor_world, out).counts["written"] == 32
    (out / LOCK_NAME).write_text("{garbage")  # a crash while writing the lock
    assert run_prepare(vigor_world, out).shards_kept > 0
    (out / LOCK_NAME).write_text(json.dumps({"host": "elsewhere", "pid": 1, "started": "x"}))
    with pytest.raises(OutputBusyError, match="pid 1 on elsewhere"):
        run_prepare(vigor_world, out)  # another host's lock is never guessed stale


@pytest.mark.slow
def test_folder_of_another_config_is_refused_without_overwrite(vigor_world, small_dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(small_dataset, out)
    before = shard_bytes(out)
    with pytest.raises(OutputBusyError, match="--overwrite"):
        run_prepare(vigor_world, out, small_config("shard_size=5"))
    assert shard_bytes(out) == before  # nothing touched
    result = run_prepare(vigor_world, out, small_config("shard_size=5"), overwrite=True)
    assert result.counts["written"] == 32
    tars = {str(p.relative_to(out)) for p in (out / "shards").rglob("*.tar")}
    listed = {s["url"] for s in json.loads((out / "manifest.json").read_text())["shards"]}
    assert tars == listed  # no orphan shards of the earlier config


def test_rerun_redoes_a_kept_shard_changed_in_place_and_a_garbage_marker(vigor_world, small_dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(small_dataset, out)
    tar = sorted((out / "shards" / "images").rglob("*.tar"))[0]
    data = bytearray(tar.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes
    tar.write_bytes(bytes(data))
    marker = sorted((out / "_commits" / "images").glob("*.json"))[-1]
    marker.write_text("not json at all")
    result = run_prepare(vigor_world, out)
    assert result.shards_done == 2 and result.counts["written"] == 32
    assert shard_bytes(out) == shard_bytes(small_dataset)


@pytest.mark.slow
def test_resume_or_new_stage_with_other_labels_is_refused(world_copy, small_dataset, tmp_path):
    """The manifest records the label folder and each label file's sha256; a rerun that reads
    another label version (same config, edited files) is refused with both named."""
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    files = manifest["source"]["label_files"]
    assert len(files) == 12 and all(len(v) == 64 for v in files.values())  # 4 cities x 3 split files
    assert manifest["source"]["label_folder"].endswith("splits__corrected")
    out = tmp_path / "out"
    shutil.copytree(small_dataset, out)
    label = world_copy / "splits__corrected" / "Chicago" / "same_area_balanced_train__corrected.txt"
    label.write_text(label.read_text().replace(".0 ", ".5 ", 1))  # one delta moved half a pixel
    with pytest.raises(OutputBusyError, match=r"built from the labels in .*splits__corrected .*this run reads"):
        run_prepare(world_copy, out)
    assert run_prepare(world_copy, out, overwrite=True).counts["written"] == 32


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _foreign_folder(path: Path) -> dict[str, bytes]:
    """Someone else's folder with files that have our names and temporary-looking names."""
    for name, data in {"manifest.json": b'{"theirs": 1}', "index.parquet": b"their table",
                       "shards/images/g/x.tar": b"their tar", ".notes.tmp-123": b"their draft",
                       "deep/er/.paper.tex.tmp-9-ab": b"their paper", "splits__corrected/NewYork/a.txt": b"labels"
                       }.items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_bytes(data)
    return _snapshot(path)


@pytest.mark.slow
def test_commands_refuse_a_folder_that_is_not_ours_and_touch_nothing(vigor_world, dressd_world, small_dataset,
                                                                      tmp_path):
    theirs = tmp_path / "theirs"
    before = _foreign_folder(theirs)
    manifest = str(small_dataset / "manifest.json")
    for cmd in (_cmd(vigor_world, theirs), _cmd(vigor_world, theirs) + ["--overwrite"],
                [PIPELINE, "synth", "--layout", "vigor", "--out", str(theirs), "--panoramas", "4"],
                [PIPELINE, "report", manifest, "--out", str(theirs)],
                [PIPELINE, "publish", manifest, "--to", str(theirs)],
                [PIPELINE, "build-cvfm", "--root", str(dressd_world), "--out", str(theirs)]):
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 1 and len(lines) == 1 and "Traceback" not in run.stderr, (cmd, run.stderr)
        assert str(theirs) in lines[0] and "did not" in lines[0], (cmd, lines)
        assert _snapshot(theirs) == before, cmd


@pytest.mark.slow
def test_overwrite_removes_only_what_our_jobs_wrote(vigor_world, small_dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(small_dataset, out)
    group = sorted((out / "shards" / "images").iterdir())[0]
    theirs = {group / "README.txt": b"a note someone left", out / "shards" / "images" / ".keep.tmp-1": b"x",
              out / "notes" / ".draft.tmp-77": b"their draft"}
    for path, data in theirs.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    ours = group / f".{sorted(group.glob('*.tar'))[0].name}.vbtmp-999999-deadbeef"
    ours.write_bytes(b"a temporary file a killed job of ours left")
    result = run_prepare(vigor_world, out, small_config("shard_size=5"), overwrite=True)
    assert result.counts["written"] == 32 and verify(str(out / "manifest.json")).ok
    assert all(path.read_bytes() == data for path, data in theirs.items()) and not ours.exists()


@pytest.mark.slow
def test_synth_claims_its_root_and_inspect_writes_what_it_says(small_dataset, tmp_path):
    root = tmp_path / "w"
    run = subprocess.run([PIPELINE, "synth", "--layout", "vigor", "--out", str(root), "--panoramas", "4"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and (root / OWNER_MARKER).is_file(), run.stderr
    run = subprocess.run([PIPELINE, "synth", "--layout", "vigor", "--out", str(root), "--panoramas", "4"],
                         capture_output=True, text=True, timeout=300)  # ours: rendered again
    assert run.returncode == 0, run.stderr
    with pytest.raises(ForeignFolderError, match="not a folder"):
        claim_output(root / "_synth" / "truth.json", "report")
    key = pq.read_table(small_dataset / "index.parquet", columns=["key"])["key"][0].as_py()
    png = tmp_path / "missing" / "folder" / "k.png"
    run = subprocess.run([PIPELINE, "inspect", str(small_dataset / "manifest.json"), "--key", key, "--out", str(png)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and png.stat().st_size > 0, run.stderr
    run = subprocess.run([PIPELINE, "inspect", str(small_dataset / "manifest.json"), "--key", key, "--out",
                          str(tmp_path / "k.nope")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "k.nope" in run.stderr and not (tmp_path / "k.nope").exists(), run.stderr


@pytest.mark.slow
def test_the_local_cluster_listens_on_loopback_only(vigor_world, tmp_path):
    seen = {}

    def look(client):
        info = client.scheduler_info()
        seen["scheduler"] = info["address"]
        seen["workers"] = list(info["workers"])

    run_prepare(vigor_world, tmp_path / "out", on_client=look)
    assert seen["scheduler"].startswith("tcp://127.0.0.1:")
    assert seen["workers"] and all(w.startswith("tcp://127.0.0.1:") for w in seen["workers"]), seen
