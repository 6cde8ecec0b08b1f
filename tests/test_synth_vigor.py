"""The synthetic world is written in VIGOR's exact layout, and its labels are Web Mercator's."""

import re

import cv2
import pytest

from viewbridge import geometry

PANO_RE = re.compile(r"^[A-Za-z0-9_-]{22},-?\d+\.\d{6},-?\d+\.\d{6},\.jpg$")
SAT_RE = re.compile(r"^satellite_-?\d+\.\d+_-?\d+\.\d+\.png$")


def test_layout_file_names_and_sizes(vigor_world):
    for city in ("NewYork", "Seattle", "SanFrancisco", "Chicago"):
        panos = sorted((vigor_world / city / "panorama").iterdir())
        sats = sorted((vigor_world / city / "satellite").iterdir())
        assert panos and sats
        assert all(PANO_RE.match(p.name) for p in panos)
        assert all(SAT_RE.match(s.name) for s in sats)
        assert cv2.imread(str(panos[0])).shape == (1024, 2048, 3)
        assert cv2.imread(str(sats[0])).shape == (640, 640, 3)
        for folder, suffix in (("splits", ""), ("splits__corrected", "__corrected")):
            base = vigor_world / folder / city
            for name in ("same_area_balanced_train", "same_area_balanced_test", "pano_label_balanced"):
                text = (base / f"{name}{suffix}.txt").read_text()
                assert not text.endswith("\n")  # like VIGOR: no trailing newline
                assert all(len(line.split()) == 13 for line in text.splitlines())
            assert (base / "satellite_list.txt").is_file()


def test_labels_agree_with_true_camera(vigor_world, truth):
    cams = {p["panoid"]: p for p in truth["panoramas"]}
    lines = (vigor_world / "splits__corrected" / "Chicago" / "pano_label_balanced__corrected.txt")
    for line in lines.read_text().splitlines():
        f = line.split()
        cam = cams[f[0].split(",")[0]]
        for k in range(4):
            name, d_row, d_col = f[1 + 3 * k], float(f[2 + 3 * k]), float(f[3 + 3 * k])
            lat, lon = (float(v) for v in name[len("satellite_"):-len(".png")].split("_"))
            true_row, true_col = geometry.mercator_delta(cam["lat"], cam["lon"], lat, lon)
            assert d_row == pytest.approx(true_row, abs=0.5)
            assert d_col == pytest.approx(true_col, abs=0.5)
        assert abs(float(f[2])) <= 200 and abs(float(f[3])) <= 200  # positive: camera near centre


@pytest.mark.slow
def test_same_seed_same_world(vigor_world, tmp_path):
    from pipeline.synth.vigor_layout import write_vigor_world

    write_vigor_world(tmp_path, panoramas=4, seed=0, workers=1, cities=("Chicago",))
    write_vigor_world(tmp_path / "again", panoramas=4, seed=0, workers=1, cities=("Chicago",))
    a = sorted(p.name for p in (tmp_path / "Chicago" / "panorama").iterdir())
    b = sorted(p.name for p in (tmp_path / "again" / "Chicago" / "panorama").iterdir())
    assert a == b
    assert (tmp_path / "Chicago" / "panorama" / a[0]).read_bytes() == \
        (tmp_path / "again" / "Chicago" / "panorama" / a[0]).read_bytes()


def _names(path):
    return [line.split()[0] for line in path.read_text().splitlines()]


def test_same_area_lists_split_every_panorama_once_at_the_asked_share(vigor_world, tmp_path):
    from pipeline.synth.vigor_layout import write_vigor_world

    halves = vigor_world / "splits__corrected" / "Chicago"
    assert len(_names(halves / "same_area_balanced_train__corrected.txt")) == 4  # VIGOR: halves
    assert len(_names(halves / "same_area_balanced_test__corrected.txt")) == 4
    write_vigor_world(tmp_path, panoramas=10, seed=0, workers=1, cities=("Chicago",), test_fraction=0.2)
    for folder, suffix in (("splits", ""), ("splits__corrected", "__corrected")):
        base = tmp_path / folder / "Chicago"
        train = _names(base / f"same_area_balanced_train{suffix}.txt")
        test = _names(base / f"same_area_balanced_test{suffix}.txt")
        assert (len(train), len(test)) == (8, 2)
        assert sorted(train + test) == sorted(_names(base / f"pano_label_balanced{suffix}.txt"))


def test_smaller_panoramas_show_the_same_world(tmp_path):
    """``pano_size`` renders the same cameras and scene at another resolution (for tests that
    need many panoramas): the full-size file, area-resized, matches pixel for pixel but at edges."""
    import numpy as np

    from pipeline.synth.vigor_layout import write_vigor_world

    write_vigor_world(tmp_path / "full", panoramas=2, seed=0, workers=1, cities=("Chicago",))
    write_vigor_world(tmp_path / "small", panoramas=2, seed=0, workers=1, cities=("Chicago",),
                      pano_size=(256, 512))
    full = sorted((tmp_path / "full" / "Chicago" / "panorama").iterdir())
    assert [p.name for p in full] == sorted(p.name for p in (tmp_path / "small" / "Chicago" / "panorama").iterdir())
    for path in full:
        small = cv2.imread(str(tmp_path / "small" / "Chicago" / "panorama" / path.name)).astype(float)
        assert small.shape == (256, 512, 3)
        reduced = cv2.resize(cv2.imread(str(path)), (512, 256), interpolation=cv2.INTER_AREA).astype(float)
        diff = np.abs(reduced - small).max(-1)
        assert np.median(diff) <= 1 and diff.mean() < 4


@pytest.mark.slow
def test_cli_synth_takes_the_test_share_and_panorama_size(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    pipeline = str(Path(sys.executable).parent / "pipeline")
    run = subprocess.run([pipeline, "synth", "--layout", "vigor", "--out", str(tmp_path / "w"), "--panoramas", "8",
                          "--workers", "1", "--test-fraction", "0.25", "--pano-size", "128x256"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    panos = list((tmp_path / "w").glob("*/panorama/*.jpg"))
    assert len(panos) == 8 and cv2.imread(str(panos[0])).shape == (128, 256, 3)
    tests = [_names(p) for p in (tmp_path / "w" / "splits__corrected").glob("*/same_area_balanced_test__corrected.txt")]
    assert sum(map(len, tests)) == 4  # 2 per city, a quarter of each in test, rounded up to whole panoramas
    bad = subprocess.run([pipeline, "synth", "--out", str(tmp_path / "x"), "--pano-size", "512x512"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "W = 2 H" in bad.stderr
