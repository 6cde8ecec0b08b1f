"""`pipeline audit-labels`: planted label errors are found with their true size; clean labels agree."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from pipeline.commands.audit_labels import audit_labels

PIPELINE = str(Path(sys.executable).parent / "pipeline")
LABELS = "splits__corrected"


def test_clean_synthetic_labels_agree_within_a_pixel(vigor_world):
    audit = audit_labels(str(vigor_world))
    assert not audit.malformed
    assert len(audit.rows) == 4 * sum(1 for p in (vigor_world / LABELS).rglob("*balanced*.txt")
                                      for line in p.read_text().splitlines() if line.strip())
    assert max(r["diff_px"] for r in audit.rows) <= 1.0  # the files' deltas are whole pixels


def test_planted_errors_are_reported_exactly(vigor_world, tmp_path):
    root = tmp_path / "labels_only"
    shutil.copytree(vigor_world / LABELS, root / LABELS)  # a partial download: labels, no image
    planted = {}
    for n, (city, row_shift, col_shift, tile) in enumerate((("Chicago", 3, 0, 0), ("Seattle", -6, 8, 0),
                                                             ("NewYork", 0, 5, 2))):
        path = root / LABELS / city / "same_area_balanced_train__corrected.txt"
        lines = path.read_text().splitlines()
        fields = lines[n].split()
        fields[2 + 3 * tile] = f"{float(fields[2 + 3 * tile]) + row_shift:.1f}"
        fields[3 + 3 * tile] = f"{float(fields[3 + 3 * tile]) + col_shift:.1f}"
        lines[n] = " ".join(fields)
        path.write_text("\n".join(lines + ["short line"]))
        planted[(city, n + 1, tile)] = (row_shift**2 + col_shift**2) ** 0.5
    out = tmp_path / "audit"
    run = subprocess.run([PIPELINE, "audit-labels", "--root", str(root), "--out", str(out)], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    rows = pq.read_table(out / "audit.parquet").to_pylist()
    found = {(r["city"], r["line"], r["tile_index"]): r["diff_px"] for r in rows
             if r["diff_px"] > 1 and r["split_file"] == "same_area_balanced_train__corrected.txt"}
    assert set(found) == set(planted)
    for where, size in planted.items():
        assert found[where] == pytest.approx(size, abs=0.75), where  # the planted shift, to rounding
    assert sum(r["diff_px"] > 1 for r in rows) == 3  # nothing else
    assert "malformed lines: 3" in run.stdout and "same_area_balanced_train__corrected.txt:" in run.stdout
    assert "semi-positive" in run.stdout and "positive" in run.stdout
    for city in ("Chicago", "Seattle", "NewYork", "SanFrancisco"):
        assert cv2.imread(str(out / f"{city}_histogram.png")) is not None


def test_dressd_cameras_against_their_tile_centres(dressd_world, tmp_path):
    """Synthetic DReSS-D tiles are centred on their cameras (as Slice-Loc assumes): every pair within a
    pixel. A tile box moved 40 px east is reported with that distance, through the CLI."""
    from pipeline.commands.audit_labels import audit_dressd

    clean = audit_dressd(str(dressd_world))
    assert clean.rows and not clean.malformed and max(r["diff_px"] for r in clean.rows) < 1.0
    root = tmp_path / "world"
    shutil.copytree(dressd_world, root)
    moved = clean.rows[0]
    tl = root / Path(moved["tile"]).parent.relative_to(dressd_world) / "tl_pos.txt"  # in the copy
    (tl_lon, tl_lat), (br_lon, br_lat) = [map(float, line.split()) for line in tl.read_text().splitlines()]
    shift = 40 / 1280 * (br_lon - tl_lon)  # the box 40 px east: the camera lands 40 px west of the centre
    tl.write_text(f"{tl_lon + shift!r} {tl_lat!r}\n{br_lon + shift!r} {br_lat!r}\n")
    run = subprocess.run([str(Path(sys.executable).parent / "pipeline"), "audit-labels", "--dataset", "dressd",
                          "--root", str(root), "--out", str(tmp_path / "audit")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = {r["key"]: r for r in pq.read_table(tmp_path / "audit" / "audit.parquet").to_pylist()}
    assert rows[moved["key"]]["diff_px"] == pytest.approx(40.0, abs=0.5)
    assert sum(r["diff_px"] > 1 for r in rows.values()) == 1 and "camera vs tile centre" in run.stdout
