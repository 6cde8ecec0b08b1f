"""Training from the real stream: exact resume, clear errors, the CLI's outputs."""

import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.commands.training import run_evaluate, run_train, train_config
from pipeline.storage.provenance import code_version
from pipeline.stream import StreamError, open_stream
from viewbridge.checkpoint import CheckpointError, load_checkpoint
from viewbridge.train import TrainConfig, TrainConfigError, learning_rate

PIPELINE = str(Path(sys.executable).parent / "pipeline")
TINY = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "tiny.yaml")


@pytest.fixture(scope="module")
def featured(featured_dataset):
    return featured_dataset


def _weights(run: Path) -> dict:
    return load_checkpoint(run / "last.pt")[0]["model"]


def test_resume_continues_to_the_same_weights(featured, tmp_path):
    torch.set_num_threads(1)
    manifest = str(featured / "manifest.json")
    steps = ("train.epochs=5", "stream.batch_size=4", "train.warmup_steps=5")  # the ramp spans the resume
    run_train(manifest, "same_area/train", train_config(TINY, (*steps, "train.max_steps=7")), tmp_path / "a",
              log=lambda *_: None)
    run_train(manifest, "same_area/train", train_config(TINY, (*steps, "train.max_steps=3")), tmp_path / "b",
              log=lambda *_: None)
    run_train(manifest, "same_area/train", train_config(TINY, (*steps, "train.max_steps=7")), tmp_path / "b",
              log=lambda *_: None)  # resumed mid-epoch from b/last.pt
    a, b = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
    rows = list(csv.DictReader(open(tmp_path / "b" / "train_log.csv")))
    assert [int(r["step"]) for r in rows] == list(range(1, 8))
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3 * k / 5 for k in (1, 2, 3, 4, 5, 5, 5)])


def test_cosine_schedule_warms_up_then_decays_to_zero_at_max_steps():
    cfg = TrainConfig(lr=1e-3, lr_schedule="cosine", warmup_steps=10, max_steps=110)
    lrs = [learning_rate(cfg, s) for s in range(110)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert lrs[60] == pytest.approx(5e-4)  # half-way through the decay
    assert all(a >= b for a, b in zip(lrs[9:-1], lrs[10:], strict=True))
    assert lrs[-1] < 1e-6
    with pytest.raises(TrainConfigError, match="max_steps"):
        TrainConfig(lr_schedule="cosine")
    with pytest.raises(TrainConfigError, match="expected constant or cosine"):
        TrainConfig(lr_schedule="step")


def test_bad_train_section_fails_before_the_stream_starts(featured, tmp_path, monkeypatch):
    import pipeline.commands.training

    def no_stream(*_, **__):
        raise AssertionError("the stream was opened")

    monkeypatch.setattr(pipeline.commands.training, "open_stream", no_stream)
    with pytest.raises(TrainConfigError, match="set train.max_steps"):
        run_train(str(featured / "manifest.json"), "same_area/train",
                  train_config(TINY, ("train.lr_schedule=cosine",)), tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_checkpoint_from_another_config_is_refused(featured, tmp_path):
    manifest = str(featured / "manifest.json")
    run_train(manifest, "same_area/train", train_config(TINY, ("train.max_steps=1",)), tmp_path,
              log=lambda *_: None)
    with pytest.raises(CheckpointError, match="another model config"):
        run_train(manifest, "same_area/train", train_config(TINY, ("train.max_steps=2", "model.d_model=16")),
                  tmp_path, log=lambda *_: None)


def test_missing_features_and_split_are_clear_errors(small_dataset, tmp_path):
    images_only = small_dataset
    with pytest.raises(StreamError, match="no cached DINOv2 features"):
        run_train(str(images_only / "manifest.json"), "same_area/train", train_config(TINY, ()), tmp_path / "r")
    with pytest.raises(StreamError, match="no split 'same_area/trian'"):
        run_train(str(images_only / "manifest.json"), "same_area/trian", train_config(TINY, ()), tmp_path / "r")
    with pytest.raises(StreamError, match="needs a DINOv2 folder"):
        run_train(str(images_only / "manifest.json"), "same_area/train",
                  train_config(TINY, ("backbone.source=online",)), tmp_path / "r")


def test_height_loss_without_the_height_stage_is_refused(featured, tmp_path):
    import shutil

    no_height = tmp_path / "no_height"
    shutil.copytree(featured, no_height)
    manifest = json.loads((no_height / "manifest.json").read_text())
    for member in ("height.npy", "height_layer.npy"):
        manifest["fields"].pop(member)
    (no_height / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StreamError, match="--stages height"):
        run_train(str(no_height / "manifest.json"), "same_area/train", train_config(TINY, ()), tmp_path / "r")
    assert not (tmp_path / "r").exists()
    run_train(str(no_height / "manifest.json"), "same_area/train",
              train_config(TINY, ("train.height_weight=0", "train.max_steps=1")), tmp_path / "ok", log=lambda *_: None)
    assert (tmp_path / "ok" / "last.pt").is_file()


def test_online_backbone_gives_the_cached_tokens(featured, tiny_models):
    """The online path (DINOv2 on the streamed images) feeds the model what `prepare` cached."""
    from pipeline.model_stages.online_backbone import OnlineFeatures
    from pipeline.stages.features import cosine

    manifest = str(featured / "manifest.json")
    cfg = train_config(TINY, ("stream.batch_size=8", f"backbone.weights={tiny_models['dinov2']}",
                              "backbone.pano_input=[126,252]", "backbone.sat_input=[126,126]"))
    cached = next(iter(open_stream(manifest, "same_area/train", fields=("grd_dino", "sat_dino", "meta"),
                                   batch_size=8, shuffle=False)))
    online = next(iter(OnlineFeatures(open_stream(manifest, "same_area/train", fields=("pano", "sat", "meta"),
                                                  batch_size=8, shuffle=False), cfg["backbone"], "cpu")))
    assert online["key"] == cached["key"]
    for member in ("grd_dino", "sat_dino"):
        assert online[member].shape == cached[member].shape
        cos = cosine(online[member].numpy(), cached[member].float().numpy())
        assert cos.mean() > 0.98 and cos.min() > 0.8, (member, cos.mean(), cos.min())


@pytest.mark.slow
def test_train_with_the_online_backbone(small_dataset, tiny_models, tmp_path):
    images_only = small_dataset
    run = subprocess.run([PIPELINE, "train", "--manifest", str(images_only / "manifest.json"), "--config", TINY,
                          "--dinov2", tiny_models["dinov2"], "--set", "train.max_steps=2",
                          "--set", "train.use_height_loss=false",
                          "--set", "backbone.pano_input=[126,252]", "--set", "backbone.sat_input=[126,126]",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert len(list(csv.DictReader(open(tmp_path / "run" / "train_log.csv")))) == 2
    run = subprocess.run([PIPELINE, "train", "--manifest", str(images_only / "manifest.json"), "--config", TINY,
                          "--dinov2", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run2")],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 1 and "nowhere" in run.stderr and "DINOv2 weights folder" in run.stderr


@pytest.mark.slow
def test_cli_train_then_evaluate(featured, tmp_path):
    manifest = str(featured / "manifest.json")
    run = subprocess.run([PIPELINE, "train", "--manifest", manifest, "--config", TINY, "--set", "train.epochs=2",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    for name in ("last.pt", "train_log.csv", "val_log.csv", "loss.png", "config.json"):
        assert (tmp_path / "run" / name).is_file(), name
    out_csv = tmp_path / "eval.csv"
    ckpt = str(tmp_path / "run" / "last.pt")
    run = subprocess.run([PIPELINE, "evaluate", "--manifest", manifest, "--checkpoint", ckpt,
                          "--config", TINY, "--split", "same_area/test", "--split", "cross_area/test",
                          "--orientation", "known", "--orientation", "unknown", "--ransac",
                          "--out-csv", str(out_csv), "--out", str(tmp_path / "eval")],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 1 and "--approximate-roll" in run.stderr  # unknown needs --dinov2 or the flag
    run = subprocess.run([PIPELINE, "evaluate", "--manifest", manifest, "--checkpoint", ckpt,
                          "--config", TINY, "--split", "same_area/test", "--split", "cross_area/test",
                          "--orientation", "known", "--orientation", "unknown", "--ransac", "--approximate-roll",
                          "--out-csv", str(out_csv), "--out", str(tmp_path / "eval")],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(out_csv)))
    assert len(rows) == 8 and list(rows[0]) == ["split", "orientation", "ransac", "solver", "roll", "n",
                                                "loc_fg2_mean_m", "loc_fg2_median_m", "loc_mean_m", "loc_median_m",
                                                "ori_mean_deg", "ori_median_deg", "checkpoint_sha256", "dataset",
                                                "dataset_sha256", "code_version", "command"]
    for r in rows:  # what made each row, checkable against the files
        assert r["checkpoint_sha256"] == hashlib.sha256(open(ckpt, "rb").read()).hexdigest()
        assert r["dataset_sha256"] == hashlib.sha256(open(manifest, "rb").read()).hexdigest()
        assert r["code_version"] == code_version() and r["command"].startswith("pipeline evaluate --manifest")
    meta = load_checkpoint(ckpt)[1]
    assert meta["run"]["code_version"] == code_version() and meta["run"]["command"].startswith("pipeline train")
    assert meta["dataset"]["sha256"] == r["dataset_sha256"] and meta["run"]["model"]["surface"] == "accumulated"
    given = [r for r in rows if r["solver"] == "given"]  # the heading given: FG2's error is ours
    assert given and all(abs(float(r["loc_fg2_mean_m"]) - float(r["loc_mean_m"])) < 1e-4 for r in given)
    assert {(r["orientation"], r["solver"], r["roll"]) for r in rows} == {("known", "given", "none"),
                                                                         ("unknown", "solve", "token-roll")}
    assert "loc mean" in run.stdout and "token-roll" in run.stdout
    assert (tmp_path / "eval" / "samples.png").is_file()
    assert len(list((tmp_path / "eval").glob("*.parquet"))) == 8


@pytest.mark.slow
def test_known_orientation_solver_solve_reports_yaw_and_given_keeps_it(featured, tmp_path):
    """model.known_yaw: solve (FG2) fits the full pose for north-aligned input and reports its yaw
    error; given hands the true heading to the solver (no yaw error, as before)."""
    manifest = str(featured / "manifest.json")
    steps = ("train.max_steps=6", "stream.batch_size=4")
    for solver in ("solve", "given"):
        cfg = train_config(TINY, (*steps, f"model.known_yaw={solver}"))
        run_train(manifest, "same_area/train", cfg, tmp_path / solver, log=lambda *_: None)
        summary, records = run_evaluate(manifest, "same_area/test", str(tmp_path / solver / "last.pt"), "known",
                                        False, cfg, None)
        assert summary["solver"] == solver and summary["roll"] == "none"
        if solver == "solve":
            assert summary["ori_mean_deg"] > 0.01  # a solved yaw of a briefly trained model is never exact
        else:
            assert all(r["yaw_err_deg"] < 1e-3 for r in records)


@pytest.mark.slow
def test_rotated_evaluation_runs_dinov2_on_the_pixel_rolled_panorama(featured, tiny_models, tmp_path):
    """Frozen per-key headings; DINOv2 on the rolled pixels (the paper); refused without weights."""
    from pipeline.commands.training import model_inputs
    from pipeline.model_stages.models import load_dinov2
    from pipeline.stages.features import tensor_input, token_map
    from pipeline.stream import frozen_heading_change
    from viewbridge import geometry

    manifest = str(featured / "manifest.json")
    run_train(manifest, "same_area/train", train_config(TINY, ("train.max_steps=2",)), tmp_path / "run",
              log=lambda *_: None)
    ckpt = str(tmp_path / "run" / "last.pt")
    with pytest.raises(StreamError, match="--dinov2 DIR.*--approximate-roll"):
        run_evaluate(manifest, "same_area/test", ckpt, "unknown", False, train_config(TINY, ()), None)
    online = train_config(TINY, ("backbone.source=online", f"backbone.weights={tiny_models['dinov2']}",
                                 "backbone.pano_input=[126,252]", "backbone.sat_input=[126,126]",
                                 "stream.batch_size=4"))
    batch = next(iter(model_inputs(manifest, "same_area/test", online, False, ("pano", "sat", "meta"), "unknown")))
    stored = next(iter(open_stream(manifest, "same_area/test", fields=("pano", "meta"), batch_size=4, shuffle=False)))
    assert batch["key"] == stored["key"]
    dinov2 = load_dinov2(tiny_models["dinov2"], "cpu", "float32")
    for i, key in enumerate(batch["key"]):
        pano = stored["pano"][i].numpy()
        width = pano.shape[1]
        change = frozen_heading_change(key, "unknown")
        assert abs(geometry.wrap_degrees(float(batch["yaw"][i]) - change)) <= 180 / width + 1e-4
        shift = geometry.roll_columns_for_yaw(-change, width)  # the columns that turn north by `change`
        rolled = torch.from_numpy(np.roll(pano, shift, axis=1))[None]
        with torch.no_grad():
            direct = token_map(dinov2, tensor_input(rolled, (126, 252), "none"))[0]
        torch.testing.assert_close(batch["grd_dino"][i].float(), direct.float(), rtol=2e-3, atol=2e-3)
    first = run_evaluate(manifest, "same_area/test", ckpt, "unknown", True, online, None)
    again = run_evaluate(manifest, "same_area/test", ckpt, "unknown", True, online, None)
    assert first == again and first[0]["roll"] == "pixel"
    approx, records = run_evaluate(manifest, "same_area/test", ckpt, "20", False, train_config(TINY, ()), None,
                                   approximate_roll=True)
    assert approx["roll"] == "token-roll" and all(r["roll"] == "token-roll" for r in records)
    assert all(abs(r["true_yaw"]) <= 20 + 360 / 18 / 2 for r in records)  # +-20 deg, whole token columns


def test_frozen_headings_are_uniform_in_the_protocol_range():
    from pipeline.stream import frozen_heading_change

    keys = [f"City_{i:05d}" for i in range(4000)]
    for orientation, limit in (("unknown", 180), ("20", 20), ("30", 30)):
        values = np.array([frozen_heading_change(k, orientation) for k in keys])
        assert values.min() >= -limit and values.max() < limit
        counts = np.histogram(values, bins=8, range=(-limit, limit))[0]
        assert counts.min() > 0.8 * len(keys) / 8  # uniform
    assert frozen_heading_change("City_00001", "unknown") == frozen_heading_change("City_00001", "unknown")



def _steps_per_epoch(run: Path) -> dict[str, int]:
    rows = list(csv.DictReader(open(run / "train_log.csv")))
    return {e: sum(r["epoch"] == e for r in rows) for e in sorted({r["epoch"] for r in rows})}


@pytest.mark.slow
def test_torchrun_splits_the_global_batch_between_ranks(featured, tmp_path):
    """Two CPU ranks (gloo) share the global batch: an epoch takes as many steps as in one process."""
    manifest = str(featured / "manifest.json")
    steps = ("train.epochs=3", "stream.batch_size=4", "stream.val_split=none")
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    run = subprocess.run([*torchrun, "-m", "pipeline", "train", "--manifest", manifest, "--config", TINY,
                          *(a for s in steps for a in ("--set", s)), "--out", str(tmp_path / "ddp")],
                         capture_output=True, text=True, timeout=600, env={**os.environ, "GLOO_SOCKET_IFNAME": "lo"})
    assert run.returncode == 0, run.stderr[-3000:]
    run_train(manifest, "same_area/train", train_config(TINY, steps), tmp_path / "one", log=lambda *_: None)
    one, ddp = _steps_per_epoch(tmp_path / "one"), _steps_per_epoch(tmp_path / "ddp")
    assert ddp == one and len(one) == 3 and min(one.values()) >= 2, (ddp, one)
    _, meta = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert (meta["epoch"], meta["step"]) == (3, sum(one.values()))


def test_random_headings_in_training_roll_pixels_or_are_refused_on_cached_tokens(featured, tiny_models, tmp_path):
    """FG2 trains on pixel-rolled panoramas: unknown-orientation training on cached tokens is refused in
    one line naming --approximate-roll; with the online backbone the tokens a step sees are DINOv2 on the
    pixel-rolled panorama, and the checkpoint records the roll."""
    from pipeline.commands.training import model_inputs
    from pipeline.model_stages.models import load_dinov2
    from pipeline.stages.features import tensor_input, token_map
    from viewbridge import geometry

    manifest = str(featured / "manifest.json")
    unknown = ("stream.orientation=unknown", "train.max_steps=1", "stream.batch_size=4")
    sets = [a for s in unknown for a in ("--set", s)]
    run = subprocess.run([str(Path(sys.executable).parent / "pipeline"), "train", "--manifest", manifest,
                          "--config", TINY, "--out", str(tmp_path / "refused"), *sets],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "--approximate-roll" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    online = train_config(TINY, (*unknown, "backbone.source=online", f"backbone.weights={tiny_models['dinov2']}",
                                 "backbone.pano_input=[126,252]", "backbone.sat_input=[126,126]"))
    batch = next(iter(model_inputs(manifest, "same_area/train", online, True, ("pano", "sat", "meta"))))
    stored = {k: p for b in open_stream(manifest, "same_area/train", fields=("pano", "meta"), batch_size=4,
                                          shuffle=False) for k, p in zip(b["key"], b["pano"], strict=True)}
    dinov2 = load_dinov2(tiny_models["dinov2"], "cpu", "float32")
    for i, key in enumerate(batch["key"]):
        pano = stored[key].numpy()
        shift = geometry.roll_columns_for_yaw(-float(batch["yaw"][i]), pano.shape[1])  # north-aligned -> its yaw
        rolled = torch.from_numpy(np.roll(pano, shift, axis=1))[None]
        with torch.no_grad():
            direct = token_map(dinov2, tensor_input(rolled, (126, 252), "none"))[0]
        torch.testing.assert_close(batch["grd_dino"][i].float(), direct.float(), rtol=2e-3, atol=2e-3)
    run_train(manifest, "same_area/train", online, tmp_path / "pixel", log=lambda *_: None)
    _, meta = load_checkpoint(tmp_path / "pixel" / "last.pt")
    assert meta["train_config"]["roll"] == "pixel"
