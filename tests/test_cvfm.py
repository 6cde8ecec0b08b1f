"""DReSS-D layout, CVFM correspondence fields against the true geometry, and the CVFM evaluator."""

import csv
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.stages.cvfm import correspondence_field, decode_field, depth_grid
from pipeline.storage.members import decode_member
from pipeline.storage.shards import iter_samples
from tests.conftest import built_once, run_source
from viewbridge import geometry

PIPELINE = str(Path(sys.executable).parent / "pipeline")
CVFM_SMALL = ("shard_size=4", "pano.height=256", "pano.width=512", "sat.size=640")


def _samples(out: Path):
    for tar in sorted((out / "shards" / "images").rglob("*.tar")):
        with open(tar, "rb") as f:
            for key, members in iter_samples(f):
                yield key, {ext: decode_member(ext, d) for ext, d in members.items()}


@pytest.fixture(scope="module")
def cvfm(dressd_world, tmp_path_factory):
    return built_once(tmp_path_factory, "cvfm", lambda out: run_source("cvfm", dressd_world, out, *CVFM_SMALL))


def _true_range(boxes, cam, rays):
    """Exact distance along unit ENU rays (N, 3) to the first box or the ground (independent code)."""
    origin = np.array([cam["east"], cam["north"], cam["height"]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[:, 2] < 0, -origin[2] / rays[:, 2], np.inf)
        lo = np.stack([boxes[:, 0], boxes[:, 2], np.zeros(len(boxes))], 1)
        hi = np.stack([boxes[:, 1], boxes[:, 3], boxes[:, 4]], 1)
        t1 = (lo[None] - origin) / rays[:, None, :]
        t2 = (hi[None] - origin) / rays[:, None, :]
    t_in = np.nanmax(np.fmin(t1, t2), axis=2)
    t_out = np.nanmin(np.fmax(t1, t2), axis=2)
    hit = (t_in <= t_out) & (t_in > 0)
    t_box = np.where(hit, t_in, np.inf).min(axis=1)
    return np.minimum(t_ground, t_box)


@pytest.mark.slow
def test_dressd_prepare_reads_the_layout(dressd_world, tmp_path):
    result = run_source("dressd", dressd_world, tmp_path, "shard_size=4", "pano.height=128",
                        "pano.width=256", "sat.size=256", "sat.gsd=0.3")
    assert result.counts["written"] == 12 and result.counts["quarantined"] == 0
    truth = json.loads((dressd_world / "_synth" / "truth.json").read_text())
    zooms = {c: v["zoom"] for c, v in truth["cities"].items()}
    for _, s in _samples(tmp_path):
        meta = s["json"]
        assert meta["src_gsd"] == pytest.approx(geometry.mercator_gsd(meta["lat"], zooms[meta["city"]]),
                                                rel=6e-3)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert {g.split("-")[0] for g in manifest["splits"]["cross_area/test"]} <= {"Chicago", "Johannesburg",
                                                                                "Sydney"}
    assert manifest["splits"]["cross_area/train"]


def _split_rands(root: Path) -> dict[str, list[float]]:
    """Panorama file -> (o_rand, x_rand, y_rand) of its first split line (independent parser)."""
    out = {}
    for name in ("same_area_balanced_train", "same_area_balanced_test", "pano_label_balanced"):
        for path in sorted((root / "split_slice_loc").glob(f"*/{name}.txt")):
            for line in path.read_text().splitlines():
                fields = line.split()
                out.setdefault(fields[0], [float(v) for v in fields[1:]])
    return out


def _slice_loc_crop(tile: np.ndarray, shift: tuple[float, float], tile_gsd: float, size: int,
                    gsd: float) -> np.ndarray:
    """Slice-Loc's order, written independently: translate the tile by +shift, centre-crop the
    extent of the output, resize to ``size``."""
    moved = cv2.warpAffine(tile, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), tile.shape[1::-1],
                           flags=cv2.INTER_LINEAR)
    side = size * gsd / tile_gsd
    c = tile.shape[1] / 2
    scale = size / side
    m = np.float32([[scale, 0, (side / 2 - c) * scale + 0.5 * scale - 0.5],
                    [0, scale, (side / 2 - c) * scale + 0.5 * scale - 0.5]])
    return cv2.warpAffine(moved, m, (size, size), flags=cv2.INTER_AREA)


def test_dressd_camera_offsets_are_the_split_shifts(dressd_world, tmp_path):
    """Slice-Loc's protocol: the camera sits (x_rand, y_rand) * 160 tile px east / south of the
    crop centre, from the split file's values, and the stored crop shows exactly that."""
    size, gsd = 256, 0.3
    run_source("dressd", dressd_world, tmp_path, "shard_size=4", "pano.height=128", "pano.width=256",
               f"sat.size={size}", f"sat.gsd={gsd}", "sat.codec=png")
    rands = _split_rands(dressd_world)
    index = {r["key"]: r for r in pq.read_table(tmp_path / "index.parquet").to_pylist()}
    checked = 0
    for key, s in _samples(tmp_path):
        meta = s["json"]
        _, x_rand, y_rand = rands[meta["pano_name"]]
        assert index[key]["shift_x_px"] == pytest.approx(x_rand * 160)
        assert index[key]["shift_y_px"] == pytest.approx(y_rand * 160)
        east_m, south_m = (meta["cam_x"] - size / 2) * gsd, (meta["cam_y"] - size / 2) * gsd
        assert east_m == pytest.approx(x_rand * 160 * meta["src_gsd"], abs=gsd)  # sign and size
        assert south_m == pytest.approx(y_rand * 160 * meta["src_gsd"], abs=gsd)
        assert (meta["sat_valid_x0"], meta["sat_valid_y0"]) == (0, 0)  # no padding: the tile allows it
        assert (meta["sat_valid_x1"], meta["sat_valid_y1"]) == (size, size)
        tile = cv2.imread(str(dressd_world / meta["city"] / "sat_img" / meta["pano_name"].split(",")[1]
                              / "satellite.jpg"))
        ref = _slice_loc_crop(tile, (x_rand * 160, y_rand * 160), meta["src_gsd"], size, gsd)
        stored = cv2.cvtColor(s["sat.png"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        (dx, dy), _ = cv2.phaseCorrelate(stored, cv2.cvtColor(ref, cv2.COLOR_BGR2GRAY).astype(np.float32))
        assert np.hypot(dx, dy) < 1.0, key  # the camera pixel of the metadata is the image's
        checked += 1
    assert checked == 12


def test_field_matches_the_true_ray_hits(cvfm, dressd_world):
    out, result = cvfm
    truth = json.loads((dressd_world / "_synth" / "truth.json").read_text())
    cams = {p["panoid"]: p for p in truth["panoramas"]}
    checked = 0
    for key, s in _samples(out):
        meta = s["json"]
        cam = cams[meta["pano_name"].split(",")[1]]
        boxes = np.load(dressd_world / "_synth" / f"{meta['city']}_scene.npz")["boxes"]
        field, valid = decode_field(s["cvfm.npz"])
        W, H = meta["pano_width"], meta["pano_height"]
        gx, gy = depth_grid(*valid.shape, (W, H))
        idx = np.flatnonzero(valid.ravel())
        pick = np.random.default_rng(0).choice(idx, size=min(300, idx.size), replace=False)
        rays = geometry.pano_pixel_to_ray(gx.ravel()[pick], gy.ravel()[pick], W, H)
        t = _true_range(boxes, cam, rays)
        hit = rays * t[:, None]
        sx, sy = geometry.enu_to_sat_pixel(hit[:, 0], hit[:, 1], meta["cam_x"], meta["cam_y"], meta["gsd"])
        err = np.hypot(field.reshape(-1, 2)[pick, 0] - sx, field.reshape(-1, 2)[pick, 1] - sy)
        horizontal = np.hypot(rays[:, 0], rays[:, 1])
        quantisation_px = 0.1 * horizontal / meta["gsd"]  # half a 0.2 m depth step, seen from above
        within = err <= 0.5 + quantisation_px
        assert within.mean() >= 0.9, f"{key}: {within.mean():.0%} of sampled pixels agree"
        assert np.median(err) < 0.5 + 0.1 / meta["gsd"]
        checked += 1
    assert checked == result.counts["written"] >= 10


def test_valid_area_cut_and_image_bounds_hold_exactly(cvfm):
    out, _ = cvfm
    for _, s in _samples(out):
        meta = s["json"]
        field, valid = decode_field(s["cvfm.npz"])
        f = field[valid]
        dist = np.hypot(f[:, 0] - meta["cam_x"], f[:, 1] - meta["cam_y"]) * meta["gsd"]
        assert dist.max() <= 30.0 + 0.1 * meta["gsd"]  # stored to 0.1 px
        assert f.min() >= 0 and f.max() < meta["sat_size"]
        assert meta["valid_fraction"] == pytest.approx(valid.mean())
        assert sum(meta["distance_hist"]) == int(valid.sum())


def _predictions(out: Path, shift=(0.0, 0.0), outside=0, n=30):
    rows = []
    for key, s in _samples(out):
        meta = s["json"]
        field, valid = decode_field(s["cvfm.npz"])
        gx, gy = depth_grid(*valid.shape, (meta["pano_width"], meta["pano_height"]))
        ii, jj = np.nonzero(valid)
        take = np.linspace(0, len(ii) - 1, n).astype(int)
        for rank, k in enumerate(take):
            i, j = ii[k], jj[k]
            grd = (gx[i, j], gy[i, j])
            if rank < outside:  # a ground point in the sky row: outside the valid area
                grd = (gx[0, j], gy[0, j])
            rows.append({"key": key, "rank": rank, "grd_x": grd[0], "grd_y": grd[1],
                         "sat_x": field[i, j, 0] + shift[0], "sat_y": field[i, j, 1] + shift[1],
                         "score": 1.0 - rank / n})
    return pa.Table.from_pylist(rows)


def _evaluate(cvfm_dir: Path, table, tmp_path, *extra):
    preds = tmp_path / "preds.parquet"
    pq.write_table(table, preds)
    csv_path = tmp_path / "scores.csv"
    run = subprocess.run([PIPELINE, "evaluate-matches", "--cvfm", str(cvfm_dir / "manifest.json"),
                          "--matches", str(preds), "--out-csv", str(csv_path), *extra],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return list(csv.DictReader(open(csv_path))), run.stdout


def test_evaluator_perfect_shifted_and_outside_matches(cvfm, tmp_path):
    out, _ = cvfm
    rows, text = _evaluate(out, _predictions(out), tmp_path)
    assert [float(rows[0][k]) for k in ("pct_5px", "pct_10px", "pct_15px", "valid")] == [100, 100, 100, 1]
    manifest_bytes = (out / "manifest.json").read_bytes()
    assert rows[0]["dataset_sha256"] == hashlib.sha256(manifest_bytes).hexdigest()
    assert rows[0]["predictions_sha256"] == hashlib.sha256((tmp_path / "preds.parquet").read_bytes()).hexdigest()
    assert rows[0]["command"].startswith("pipeline evaluate-matches --cvfm")
    assert "N_mch" in text and "<=15px" in text
    rows, _ = _evaluate(out, _predictions(out, shift=(7.0, 0.0)), tmp_path)
    assert [float(rows[0][k]) for k in ("pct_5px", "pct_10px", "pct_15px")] == [0, 100, 100]
    rows, _ = _evaluate(out, _predictions(out, outside=6), tmp_path)
    assert float(rows[0]["valid"]) == pytest.approx(24 / 30)
    assert float(rows[0]["pct_15px"]) == pytest.approx(100 * 24 / 30)  # outside counts as incorrect
    rows, _ = _evaluate(out, _predictions(out), tmp_path, "--topk-table")
    assert [int(r["n_matches"]) for r in rows] == list(range(10, 101, 10))


def test_dense_mode_scores_every_valid_pixel(cvfm, tmp_path):
    out, _ = cvfm
    fields = {}
    for key, s in _samples(out):
        field, valid = decode_field(s["cvfm.npz"])
        fields[key] = np.where(valid[..., None], field + np.array([0.0, 12.0]), np.nan)
    np.savez(tmp_path / "dense.npz", **fields)
    run = subprocess.run([PIPELINE, "evaluate-matches", "--cvfm", str(out / "manifest.json"), "--dense",
                          str(tmp_path / "dense.npz"), "--out-csv", str(tmp_path / "d.csv")],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    row = next(csv.DictReader(open(tmp_path / "d.csv")))
    assert (float(row["pct_10px"]), float(row["pct_15px"]), float(row["valid"])) == (0, 100, 1)


def test_cvfm_picture(cvfm, tmp_path):
    out, _ = cvfm
    pq.write_table(_predictions(out, shift=(9.0, 9.0)), tmp_path / "p.parquet")
    png = tmp_path / "cvfm.png"
    run = subprocess.run([PIPELINE, "inspect", str(out / "manifest.json"), "--out", str(png), "--matches",
                          str(tmp_path / "p.parquet")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    image = cv2.imread(str(png))
    assert image.shape[0] > 256 + 640


@pytest.mark.slow
def test_bad_inputs_are_quarantined(dressd_world, tmp_path):
    root = tmp_path / "world"
    shutil.copytree(dressd_world, root)
    truth = json.loads((root / "_synth" / "truth.json").read_text())
    cams = truth["panoramas"]
    expect = {}
    city_dir = root / cams[0]["city"]
    (city_dir / "depth" / "North" / cams[0]["depth_file"]).unlink()
    expect[f"{cams[0]['city']}_{cams[0]['panoid']}"] = "missing_file"
    d = root / cams[1]["city"] / "depth" / "North" / cams[1]["depth_file"]
    d.write_bytes(cv2.imencode(".jpg", np.zeros((100, 200, 3), np.uint8))[1].tobytes())
    expect[f"{cams[1]['city']}_{cams[1]['panoid']}"] = "bad_size"
    d = root / cams[2]["city"] / "depth" / "North" / cams[2]["depth_file"]
    d.write_bytes(cv2.imencode(".jpg", np.full((256, 512, 3), 255, np.uint8))[1].tobytes())
    expect[f"{cams[2]['city']}_{cams[2]['panoid']}"] = "bad_depth"
    tl = root / cams[3]["city"] / "sat_img" / cams[3]["panoid"] / "tl_pos.txt"
    a, b = tl.read_text().splitlines()
    tl.write_text(f"{b}\n{a}\n")  # corners swapped: not a north-up box
    expect[f"{cams[3]['city']}_{cams[3]['panoid']}"] = "bad_geo"
    (root / cams[4]["city"] / "sat_img" / cams[4]["panoid"] / "tl_pos.txt").unlink()
    expect[f"{cams[4]['city']}_{cams[4]['panoid']}"] = "missing_file"
    result = run_source("cvfm", root, tmp_path / "out", *CVFM_SMALL)
    rows = {r["key"]: r for r in pq.read_table(tmp_path / "out" / "quarantine.parquet").to_pylist()}
    for key, reason in expect.items():
        assert rows[key]["reason"] == reason, rows[key]
    c = result.counts
    assert c["input"] == c["written"] + c["quarantined"] == 12 and c["quarantined"] == len(expect)


@pytest.mark.slow
def test_accept_list_restricts_the_pairs(dressd_world, tmp_path):
    truth = json.loads((dressd_world / "_synth" / "truth.json").read_text())
    keep = {f"{p['city']}_{p['panoid']}" for p in truth["panoramas"][:5]}
    result = run_source("cvfm", dressd_world, tmp_path, *CVFM_SMALL, accept=keep | {"Nowhere_x"})
    assert result.counts["input"] == 5 and result.counts["written"] == 5
    keys = {r["key"] for r in pq.read_table(tmp_path / "index.parquet").to_pylist()}
    assert keys == keep
    assert result.info["accept_list_unmatched"] == ["Nowhere_x"]


@pytest.mark.slow
def test_fields_only_build_matches_the_full_build(cvfm, dressd_world, tmp_path):
    out, _ = cvfm
    root = tmp_path / "world"
    shutil.copytree(dressd_world, root)
    truth = json.loads((root / "_synth" / "truth.json").read_text())
    cam = truth["panoramas"][0]
    pano = next((root / cam["city"] / "panorama").glob(f"*{cam['panoid']}*"))
    pano.write_bytes(pano.read_bytes()[:5000])  # truncated: caught from the file, not by decoding it
    fields_only = tmp_path / "fields"
    run = subprocess.run([PIPELINE, "build-cvfm", "--root", str(root), "--out", str(fields_only), "--fields-only",
                          "--workers", "1", "--no-progress", *[a for kv in CVFM_SMALL for a in ("--set", kv)]],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    quarantined = pq.read_table(fields_only / "quarantine.parquet").to_pylist()
    assert [(q["key"], q["reason"]) for q in quarantined] == [(f"{cam['city']}_{cam['panoid']}", "truncated_file")]
    full = {k: s for k, s in _samples(out)}
    light = {k: s for k, s in _samples(fields_only)}
    assert set(light) == set(full) - {quarantined[0]["key"]}
    for key, s in light.items():
        assert set(s) == {"json", "cvfm.npz"}
        assert s["json"] == {**full[key]["json"], "shard": s["json"]["shard"]}
        for name in ("sat_x_dpx", "sat_y_dpx", "valid"):
            np.testing.assert_array_equal(s["cvfm.npz"][name], full[key]["cvfm.npz"][name])
    manifest = json.loads((fields_only / "manifest.json").read_text())
    assert set(manifest["fields"]) == {"json", "cvfm.npz"}
    run = subprocess.run([PIPELINE, "verify", str(fields_only / "manifest.json")], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    run = subprocess.run([PIPELINE, "inspect", str(fields_only / "manifest.json"), "--out", str(tmp_path / "x.png")],
                         capture_output=True, text=True)
    assert run.returncode == 1 and "fields-only CVFM build has no images" in run.stderr


def test_cached_ray_field_equals_the_geometry_projection():

    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 40, (64, 128)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    for yaw in (0.0, 0.7, -123.4):
        sx, sy, dist, valid = correspondence_field(depth, (512, 256), (300.5, 310.25), 0.12, 640, 30.0, yaw)
        x, y = depth_grid(64, 128, (512, 256))
        ex, ey, ed = geometry.pano_to_sat(x, y, np.nan_to_num(depth), (512, 256), (300.5, 310.25), 0.12, yaw)
        finite = np.isfinite(depth)
        np.testing.assert_allclose(sx[finite], ex[finite], atol=2e-3)
        np.testing.assert_allclose(sy[finite], ey[finite], atol=2e-3)
        np.testing.assert_allclose(dist[finite], ed[finite], atol=1e-4)
        assert not valid[~finite].any() and valid[finite].any()


def test_valid_area_measured_in_3d_is_the_horizontal_area_minus_high_points():
    depth = np.random.default_rng(1).uniform(2, 60, (64, 128)).astype(np.float32)
    args = (depth, (512, 256), (320.0, 320.0), 0.12, 640, 30.0, 15.0)
    *_, dist_h, valid_h = correspondence_field(*args)
    *_, dist_3d, valid_3d = correspondence_field(*args, distance="3d")
    np.testing.assert_array_equal(dist_3d, depth)
    assert valid_3d.sum() < valid_h.sum() and not (valid_3d & ~valid_h).any()  # 3-D >= horizontal distance
    assert (dist_3d[valid_3d] <= 30).all() and (dist_h[valid_h] <= 30).all()
    with pytest.raises(ValueError, match="valid_distance"):
        correspondence_field(*args, distance="slant")


def test_split_files_that_shift_one_panorama_differently_are_quarantined(dressd_world, tmp_path):
    """A panorama whose same-area line and cross-area line give different x_rand / y_rand: which shift
    is its truth cannot be told, so it is quarantined naming both lines; a different o_rand alone (not
    applied) is not a conflict; the counts still add up."""
    from pipeline.prepare.sources.dressd import read_dressd

    root = tmp_path / "world"
    shutil.copytree(dressd_world, root)
    cross = sorted((root / "split_slice_loc").glob("*/pano_label_balanced.txt"))[0]
    city = cross.parent.name
    same = {line.split()[0]: line for line in
            (cross.parent / "same_area_balanced_train.txt").read_text().splitlines() +
            (cross.parent / "same_area_balanced_test.txt").read_text().splitlines() if line.strip()}
    lines = cross.read_text().splitlines()
    both = [i for i, line in enumerate(lines) if line.split()[0] in same]
    assert len(both) >= 2
    moved, rotated = both[0], both[1]
    name, o, x, y = lines[moved].split()
    lines[moved] = f"{name} {o} {-float(x) or 0.5} {y}"
    name2, o2, x2, y2 = lines[rotated].split()
    lines[rotated] = f"{name2} {-float(o2) or 0.5} {x2} {y2}"
    cross.write_text("\n".join(lines) + "\n")
    index = read_dressd(str(root))
    rows = {q.key: q for q in index.quarantine}
    key = f"{city}_{name.split(',')[1]}"
    assert rows[key].reason == "conflicting_labels" and "pano_label_balanced.txt" in rows[key].detail
    assert "same_area_balanced" in rows[key].detail
    assert f"{city}_{name2.split(',')[1]}" not in rows
    assert all(s.key != key for s in index.samples)
    assert index.inputs == len(index.samples) + len(index.quarantine)
