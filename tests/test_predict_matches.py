"""CVFM predictions from a trained model: sparse top-N matches, dense maps, their scores and errors."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.commands.evaluate_matches import load_fields
from pipeline.commands.predict_matches import PredictionError, PredictOptions, predict
from pipeline.commands.training import run_train, train_config
from pipeline.prepare.source_images import decode_depth
from pipeline.prepare.sources import read_source
from pipeline.settings.config import load_config
from pipeline.storage.depth import PRESETS
from pipeline.stream import pose_labels
from tests.conftest import WIDE, built_once, run_source, synth_world
from viewbridge import dense_matching, geometry, matches
from viewbridge.checkpoint import load_checkpoint, save_checkpoint
from viewbridge.metrics import cvfm_scores, dense_scores
from viewbridge.model.config import PRE_FG2_ENCODER, ModelConfig
from viewbridge.model.viewbridge import ViewBridge

pytestmark = pytest.mark.xdist_group("learning")  # the worker that holds the wide model (conftest.wide_model)

PIPELINE = str(Path(sys.executable).parent / "pipeline")
QUICK = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "quick.yaml")
SMALL = ("shard_size=16", "pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3",
         "dinov2.pano_input=[252,504]", "dinov2.sat_input=[252,252]", "dinov2.batch_size=8")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return synth_world(tmp_path_factory, "dressd", 96)


@pytest.fixture(scope="module")
def featured_cvfm(world, tiny_models, tmp_path_factory) -> Path:
    return built_once(tmp_path_factory, "cvfm_96_features", lambda out: run_source(
        "cvfm", world, out, *SMALL, f"dinov2.weights={tiny_models['dinov2']}", stages=("images", "dinov2")))[0]


@pytest.fixture(scope="module")
def runs(learning_dataset, wide_model, tmp_path_factory) -> dict[str, Path]:
    """Models trained on VIGOR and scored on CVFM, as the paper does: the learning test's wide model,
    the same configuration and seed untrained (lr 0: one step leaves the weights as drawn), and a
    few steps of the FG2 variant."""
    torch.set_num_threads(2)
    manifest = str(learning_dataset / "manifest.json")
    out = {"trained": wide_model}
    for name, config, extra in (("untrained", WIDE, ("train.max_steps=1", "train.lr=0")),
                                ("fg2", QUICK, ("train.max_steps=20", "model.surface=fg2", "model.dustbin=scalar"))):
        folder = tmp_path_factory.mktemp(name)
        run_train(manifest, "same_area/train", train_config(config, extra), folder, log=lambda *_: None)
        out[name] = folder / "last.pt"
    return out


def _keys(featured_cvfm: Path) -> list[str]:
    return sorted(pq.read_table(featured_cvfm / "index.parquet", columns=["key"])["key"].to_pylist())


@pytest.mark.slow
def test_vigor_trained_model_matches_better_than_untrained_on_cvfm(featured_cvfm, runs):
    """Every CVFM pair is held out: the models never saw DReSS-D."""
    manifest = str(featured_cvfm / "manifest.json")
    pairs, _ = load_fields(manifest)
    keys = _keys(featured_cvfm)
    scores = {}
    for name in ("trained", "untrained"):
        rows, _, summary = predict(manifest, str(runs[name]), PredictOptions(keys=tuple(keys)), progress=False)
        assert summary["pairs"] == len(keys) >= 90 and len(rows) == 30 * len(keys)
        by_key = {}
        for r in rows:
            by_key.setdefault(r["key"], []).append(r)
        for key, rs in by_key.items():
            assert [r["rank"] for r in rs] == list(range(30))
            scores_ = [r["score"] for r in rs]
            assert scores_ == sorted(scores_, reverse=True)
            meta = pairs[key]
            w, h = meta[2]
            grd = np.array([[r["grd_x"], r["grd_y"]] for r in rs])
            sat = np.array([[r["sat_x"], r["sat_y"]] for r in rs])
            assert (grd[:, 0] >= 0).all() and (grd[:, 0] < w).all() and (grd[:, 1] >= 0).all() and (grd[:, 1] < h).all()
            assert (sat >= 0).all() and (sat < 256).all()
        predictions = {k: (np.array([[r["grd_x"], r["grd_y"]] for r in rs]),
                           np.array([[r["sat_x"], r["sat_y"]] for r in rs])) for k, rs in by_key.items()}
        scores[name] = cvfm_scores(pairs, predictions, 30)
    # measured on 160 pairs: 8.4 % against 0.6 % within 15 px; the margin is several times the noise
    assert scores["trained"].pct_15px > 3 * max(scores["untrained"].pct_15px, 0.3), scores


@pytest.mark.slow
def test_cli_predicts_evaluates_both_methods_and_draws(featured_cvfm, runs, tmp_path):
    manifest = str(featured_cvfm / "manifest.json")
    for name in ("trained", "fg2"):
        run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", str(runs[name]),
                              "--n-matches", "30", "--out", str(tmp_path / f"{name}.parquet"), "--no-progress"],
                             capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
    table = pq.read_table(tmp_path / "trained.parquet")
    assert table.column_names == ["key", "rank", "grd_x", "grd_y", "sat_x", "sat_y", "score"]
    assert table.num_rows == 30 * pq.read_metadata(featured_cvfm / "index.parquet").num_rows
    run = subprocess.run([PIPELINE, "evaluate-matches", "--cvfm", manifest, "--matches",
                          f"ViewBridge={tmp_path / 'trained.parquet'}", "--matches", f"FG2={tmp_path / 'fg2.parquet'}",
                          "--out-csv", str(tmp_path / "t3.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(tmp_path / "t3.csv")))
    assert [r["method"] for r in rows] == ["ViewBridge", "FG2"] and "FG2" in run.stdout
    key = table["key"][0].as_py()
    run = subprocess.run([PIPELINE, "inspect", manifest, "--key", key, "--matches", str(tmp_path / "trained.parquet"),
                          "--out", str(tmp_path / "k.png")], capture_output=True, text=True)
    assert run.returncode == 0 and (tmp_path / "k.png").stat().st_size > 0, run.stderr


@pytest.mark.slow
def test_every_written_match_lies_inside_its_images_nadir_included(featured_cvfm, tmp_path):
    """All 225 x 225 matches of the tiny grid (15 x 15 cells) of one pair, written by the CLI: the
    camera's own cell (the centre, at a height below the camera) projects onto the nadir, y = H, which
    float32 rounds up from the last float64 below H; every stored coordinate must index its image."""
    manifest = str(featured_cvfm / "manifest.json")
    run = subprocess.run([PIPELINE, "train", "--manifest", manifest, "--config", QUICK, "--set", "train.max_steps=1",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    key = _keys(featured_cvfm)[0]
    checkpoint = str(tmp_path / "run" / "last.pt")
    run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", checkpoint, "--key", key,
                          "--n-matches", str(15**4), "--out", str(tmp_path / "all.parquet"),
                          "--no-progress"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    table = pq.read_table(tmp_path / "all.parquet")
    assert table.num_rows == 15**4 and table.schema.field("grd_y").type == "float"
    meta = load_fields(manifest)[0][key]
    (w, h), sat_size = meta[2], 256
    cols = {c: table[c].to_numpy() for c in ("grd_x", "grd_y", "sat_x", "sat_y")}
    assert (cols["grd_y"] > h - 0.5).sum() >= 225  # the nadir case is there: every match of the centre cell
    for name, size in (("grd_x", w), ("grd_y", h), ("sat_x", sat_size), ("sat_y", sat_size)):
        v = cols[name]
        assert (v >= 0).all() and (v < size).all(), (name, float(v.min()), float(v.max()), size)
        assert (np.floor(v).astype(int) <= size - 1).all()


@pytest.mark.slow
def test_fg2_variant_switches_off_the_surface_model_and_the_refiner(featured_cvfm, tmp_path):
    run = subprocess.run([PIPELINE, "train", "--manifest", str(featured_cvfm / "manifest.json"), "--config", QUICK,
                          "--variant", "fg2", "--set", "train.max_steps=2", "--out", str(tmp_path)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    cfg = load_checkpoint(tmp_path / "last.pt")[1]["model_config"]
    assert (cfg["surface"], cfg["dustbin"], cfg["refiner"]) == ("fg2", "scalar", False)


def _true_depth(world: Path) -> dict[str, np.ndarray]:
    config = load_config("cvfm", overrides=SMALL)
    source = read_source("cvfm", str(world), config)
    return {s.key: decode_depth(Path(s.extra["depth"]).read_bytes(), s.extra["depth"], PRESETS["dressd"],
                                tuple(config["source_sizes"]["depth"])) for s in source.samples}


@pytest.mark.slow
def test_dense_maps_from_true_depth_and_true_pose_land_within_5px(world, tmp_path):
    """Depth in Depth Anything's convention (disparity at an unknown scale), the scale fitted from
    30 correspondences, every pixel projected with the true pose: the benchmark's own geometry."""
    out = tmp_path / "cvfm"
    run_source("cvfm", world, out, "shard_size=16", "pano.height=256", "pano.width=512", accept=None)
    pairs, _ = load_fields(str(out / "manifest.json"))
    index = {r["key"]: r for r in pq.read_table(out / "index.parquet").to_pylist()}
    fields, within, total = {}, 0, 0
    for key, depth in _true_depth(world).items():
        if key not in pairs:
            continue
        field, valid, pano_wh = pairs[key]
        meta = index[key]
        labels = pose_labels([meta], [meta["yaw"]])
        r, t = labels["R"][0].double().numpy(), labels["t"][0].double().numpy()
        disparity = 7.0 / depth  # larger is nearer, at an arbitrary scale
        rel = dense_matching.relative_depth(disparity, "disparity")
        ii, jj = np.nonzero(valid)
        pick = np.linspace(0, len(ii) - 1, 30).astype(int)
        gx = (jj[pick] + 0.5) * pano_wh[0] / valid.shape[1]
        gy = (ii[pick] + 0.5) * pano_wh[1] / valid.shape[0]
        points = geometry.pano_points(gx, gy, depth[ii[pick], jj[pick]], *pano_wh)
        scale = dense_matching.fit_scale(points, np.stack([gx, gy], 1), rel, pano_wh)
        assert scale == pytest.approx(7.0, rel=1e-6)  # metres per unit of 1 / disparity
        fields[key] = dense_matching.dense_field(rel, scale, r, t, pano_wh, meta["sat_size"], meta["gsd"])
        err = np.linalg.norm(fields[key] - field, axis=-1)[valid]
        predicted = np.isfinite(err)  # valid pixels beyond 35 m in 3-D (tall walls near by) are dropped
        assert np.mean(err[predicted] <= 5) >= 0.999, key
        within += int((err <= 5).sum())
        total += int(valid.sum())
    assert len(fields) == len(pairs) >= 90
    assert within / total >= 0.99
    score = dense_scores(pairs, fields)
    assert score.recall_15px >= 99.0 and score.valid > 0.5  # predictions 30-35 m away are outside the valid area
    assert score.pct_15px == pytest.approx(100 * score.valid, abs=1.0)  # precision: every valid prediction is correct


@pytest.mark.slow
def test_dense_cli_with_ground_depth_writes_a_field_per_pair(featured_cvfm, world, runs, tmp_path):
    depth = {k: (7.0 / d).astype(np.float32) for k, d in _true_depth(world).items()}
    np.savez(tmp_path / "ground_depth.npz", **depth)
    manifest = str(featured_cvfm / "manifest.json")
    run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", str(runs["trained"]),
                          "--dense", "--ground-depth", str(tmp_path / "ground_depth.npz"), "--out",
                          str(tmp_path / "dense.npz"), "--no-progress"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    pairs, _ = load_fields(manifest)
    predicted = 0
    with np.load(tmp_path / "dense.npz") as z:
        assert sorted(z.files) == sorted(pairs)
        for key in z.files:
            assert z[key].shape == pairs[key][0].shape and z[key].dtype == np.float32
            finite = z[key][np.isfinite(z[key]).all(-1)]  # none where the fitted scale puts all beyond 35 m
            assert (finite >= 0).all() and (finite < 256).all()
            predicted += len(finite)
    assert predicted > 0
    run = subprocess.run([PIPELINE, "evaluate-matches", "--cvfm", manifest, "--dense", str(tmp_path / "dense.npz"),
                          "--out-csv", str(tmp_path / "d.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    row = next(csv.DictReader(open(tmp_path / "d.csv")))
    assert row["n_matches"] == "-1" and float(row["recall_15px"]) >= 0 and int(row["predictions"]) > 0


@pytest.mark.slow
def test_bad_prediction_inputs_fail_before_any_work(featured_cvfm, world, runs, tiny_models, tmp_path):
    manifest = str(featured_cvfm / "manifest.json")
    with pytest.raises(PredictionError, match="no CVFM pair Nowhere_x"):
        predict(manifest, str(runs["trained"]), PredictOptions(keys=("Nowhere_x",)), progress=False)
    _narrow_checkpoint(tmp_path / "narrow.pt")
    with pytest.raises(PredictionError, match="12-channel features but the features here have"):
        predict(manifest, str(tmp_path / "narrow.pt"), PredictOptions(), progress=False)
    plain = tmp_path / "plain"
    run_source("cvfm", world, plain, *SMALL, accept=set(_keys(featured_cvfm)[:3]))
    with pytest.raises(PredictionError, match="no cached DINOv2 features.*--stages images,dinov2"):
        predict(str(plain / "manifest.json"), str(runs["trained"]), PredictOptions(), progress=False)
    with pytest.raises(PredictionError, match="exactly one depth source"):
        predict(manifest, str(runs["trained"]), PredictOptions(dense=True), progress=False)
    run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", str(runs["trained"]),
                          "--key", "Nowhere_x", "--out", str(tmp_path / "p.parquet")], capture_output=True, text=True)
    assert run.returncode == 1 and "no CVFM pair Nowhere_x" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "p.parquet").exists()


def test_top_matches_are_ranked_with_ties_in_index_order():
    probs = np.zeros((4, 4))
    probs[2, 1] = probs[0, 3] = probs[1, 0] = 0.5  # three equal best
    probs[2, 2] = 0.4
    g, s, v = matches.top_matches(probs, 4)
    assert list(zip(g, s, strict=True)) == [(0, 3), (1, 0), (2, 1), (2, 2)] and list(v) == [0.5, 0.5, 0.5, 0.4]
    g, s, v = matches.top_matches(probs, 4, "unique-ground")
    assert list(g) == [0, 1, 2, 3] and list(s) == [3, 0, 1, 0] and len(set(g)) == 4


def test_a_lifted_ground_cell_projects_onto_its_own_ray():
    """The ground pixel of a match sees the cell's centre at its predicted height, in the camera frame."""
    bev_n, extent = 9, 40.0
    heights = np.linspace(-3, 2, bev_n * bev_n)
    ground = np.arange(bev_n * bev_n)
    grd, sat = matches.pixel_pairs(ground, ground, heights, bev_n, extent, (512, 256), 200, 0.25)
    points = matches.lifted_ground_points(ground, heights, bev_n, extent)
    far = np.linalg.norm(points[:, :2], axis=1) > 1
    rays = geometry.pano_pixel_to_ray(grd[far, 0], grd[far, 1], 512, 256)
    np.testing.assert_allclose(rays * np.linalg.norm(points[far], axis=1)[:, None], points[far], atol=1e-3)  # float32
    east, north = geometry.sat_pixel_to_enu(sat[:, 0], sat[:, 1], 100, 100, 0.25)
    np.testing.assert_allclose(np.stack([east, north], 1), points[:, :2], atol=1e-4)


@pytest.mark.slow
def test_dense_cli_runs_depth_anything_on_the_stored_panoramas(featured_cvfm, runs, tiny_models, tmp_path):
    manifest = str(featured_cvfm / "manifest.json")
    key = _keys(featured_cvfm)[0]
    run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", str(runs["trained"]),
                          "--dense", "--depth-model", tiny_models["depth-anything"], "--key", key, "--out",
                          str(tmp_path / "dense.npz"), "--no-progress"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "depth disparity" in run.stdout  # the tiny model is a relative one: its output is a disparity
    with np.load(tmp_path / "dense.npz") as z:
        assert z.files == [key] and z[key].shape == load_fields(manifest)[0][key][0].shape


def _narrow_checkpoint(path: Path) -> None:
    """An untrained checkpoint of a narrow model that reads 12-channel features."""
    from dataclasses import asdict

    narrow = ViewBridge(ModelConfig(**PRE_FG2_ENCODER, ffn_dim=0, bev_n=9, layers=1, d_model=16, heads=2, points=2,
                                    desc_dim=16, feature_dim=12, refiner_channels=2, refiner_hidden=32, matches=64))
    save_checkpoint(path, {"model": narrow.state_dict()}, {"model_config": asdict(narrow.cfg)})


def test_a_dataset_without_correspondences_is_refused_in_one_line(small_dataset, tmp_path):
    """predict-matches on a VIGOR dataset (no CVFM fields): exit 1, one line naming the dataset and the
    command that builds a CVFM one, nothing written; a narrow untrained checkpoint is enough to get there."""
    _narrow_checkpoint(tmp_path / "narrow.pt")
    manifest = str(small_dataset / "manifest.json")
    with pytest.raises(PredictionError, match=r"a 'vigor' dataset, not CVFM \(build one with `pipeline build-cvfm"):
        predict(manifest, str(tmp_path / "narrow.pt"), PredictOptions(), progress=False)
    run = subprocess.run([PIPELINE, "predict-matches", "--cvfm", manifest, "--checkpoint", str(tmp_path / "narrow.pt"),
                          "--out", str(tmp_path / "p.parquet")], capture_output=True, text=True)
    assert run.returncode == 1 and "not CVFM" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p.parquet").exists()
