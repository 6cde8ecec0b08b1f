"""DINOv2 features and pseudo-heights as prepare stages, through the real loading code."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from transformers import AutoModel

from pipeline.commands.verify import verify
from pipeline.model_stages.models import ModelError, check_depth_anything
from pipeline.stages import features
from pipeline.stages.height import inverse_depth_to_height, layer_index, valid_mask
from pipeline.storage.members import decode_member
from pipeline.storage.shards import iter_samples
from tests.conftest import MODEL_SMALL, SMALL, model_config, run_prepare

STAGES = ("images", "dinov2", "height")


@pytest.fixture(scope="module")
def featured(featured_prepared):
    return featured_prepared


def _read(out: Path, stage: str) -> dict:
    found = {}
    for tar in sorted((out / "shards" / stage).rglob("*.tar")):
        with open(tar, "rb") as f:
            for key, members in iter_samples(f):
                found[key] = {ext: decode_member(ext, d) for ext, d in members.items()}
    return found


def _direct_tokens(path: str, image_bgr: np.ndarray, size, normalize="none") -> np.ndarray:
    """A plain transformers forward pass, written independently of the stage code."""
    model = AutoModel.from_pretrained(path).eval()
    x = cv2.resize(image_bgr, (size[1], size[0]), interpolation=cv2.INTER_AREA)[..., ::-1] / 255.0
    pixels = torch.tensor(x.transpose(2, 0, 1)[None].copy(), dtype=torch.float32)
    with torch.no_grad():
        hidden = model(pixel_values=pixels).last_hidden_state[0]
    skip = 1 + int(getattr(model.config, "num_register_tokens", 0) or 0)
    return hidden[skip:].numpy().reshape(size[0] // 14, size[1] // 14, -1)


def test_stored_features_equal_a_direct_forward_pass(featured, tiny_models):
    out, result = featured
    images, feats = _read(out, "images"), _read(out, "dinov2")
    assert set(feats) == set(images) and len(feats) == 32
    for key in sorted(feats)[:4]:
        grd = _direct_tokens(tiny_models["dinov2"], images[key]["pano.jpg"], (126, 252))
        sat = _direct_tokens(tiny_models["dinov2"], images[key]["sat.png"], (126, 126))
        assert feats[key]["grd_dino.npy"].dtype == np.float16
        np.testing.assert_allclose(feats[key]["grd_dino.npy"].astype(np.float32), grd, rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(feats[key]["sat_dino.npy"].astype(np.float32), sat, rtol=2e-3, atol=2e-3)
    manifest = json.loads((out / "manifest.json").read_text())
    spec = manifest["fields"]["grd_dino.npy"]
    assert spec["input_size"] == [126, 252] and spec["normalize"] == "none" and spec["dtype"] == "float16"
    assert len(spec["weights_sha256"]) == 64
    assert spec["fidelity"]["mean_cosine_to_fp32"] >= 0.9999
    assert manifest["stages"] == list(STAGES)


@pytest.mark.slow
def test_register_variant_and_int8_storage(vigor_world, tiny_models, tmp_path):
    config = model_config(tiny_models, "dinov2.dtype=int8")
    config["dinov2"]["weights"] = tiny_models["dinov2_registers"]
    run_prepare(vigor_world, tmp_path, config, stages=("images", "dinov2"))
    images, feats = _read(tmp_path, "images"), _read(tmp_path, "dinov2")
    key = sorted(feats)[0]
    direct = _direct_tokens(tiny_models["dinov2_registers"], images[key]["pano.jpg"], (126, 252))
    stored = feats[key]
    assert stored["grd_dino.npy"].dtype == np.int8
    back = features.decode_tokens(stored["grd_dino.npy"], stored["grd_dino.scale.npy"])
    assert features.cosine(back, direct).min() >= 0.999
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["fields"]["grd_dino.npy"]["fidelity"]["mean_cosine_to_fp32"] >= 0.999


def test_height_conversion_anchor_and_monotone_on_the_true_surface(vigor_world):
    boxes = np.load(vigor_world / "_synth" / "Chicago_scene.npz")["boxes"]
    rng = np.random.default_rng(0)
    true_h = np.where(rng.uniform(size=(64, 64)) < 0.6, 0.0, rng.choice(boxes[:, 4], (64, 64)))
    altitude = 500.0  # an overhead camera: exact inverse depth of the true surface
    inv = 1.0 / (altitude - true_h)
    for anchor in (-1.0, -3.0, -5.0):
        h = inverse_depth_to_height(inv, anchor_m=anchor)
        assert np.allclose(h[true_h == 0], anchor, atol=1e-4)  # the ground sits on the anchor
        order = np.argsort(true_h.ravel(), kind="stable")
        assert np.all(np.diff(h.ravel()[order]) >= -1e-5)  # monotone in the true height
        assert h.max() == pytest.approx(10.0, abs=1e-4)
    per_unit = inverse_depth_to_height(inv, anchor_m=-3, scale_rule="per_unit", metres_per_unit=2.0)
    assert per_unit.min() == pytest.approx(-3.0)
    assert list(layer_index(np.array([-10.0, -3.0, -2.9, 0.0, 10.0, 25.0]))) == [0, 4, 4, 5, 10, 10]


def test_padding_sets_neither_the_anchor_nor_the_scale():
    rng = np.random.default_rng(1)
    inv = rng.uniform(2.0, 3.0, (40, 40))
    box = (8.0, 4.0, 36.0, 40.0)  # a padded crop: the tile covers x 8..36, y 4..40 of 40 px
    valid = valid_mask(40, 40, box)
    assert valid.sum() == 28 * 36
    for pad in (0.0, 50.0):  # padding seen as farther than the ground, or nearer than any roof
        padded = np.where(valid, inv, pad)
        h = inverse_depth_to_height(padded, anchor_m=-3.0, top_m=10.0, valid=valid)
        assert h[valid].min() == pytest.approx(-3.0) and h[valid].max() == pytest.approx(10.0)
        assert np.all(h[~valid] == -3.0)
        np.testing.assert_allclose(h[valid], inverse_depth_to_height(inv[valid]), atol=1e-5)


def test_stored_height_maps_hit_the_anchor_inside_the_tile(featured):
    out, _ = featured
    heights, images = _read(out, "height"), _read(out, "images")
    padded = 0
    for key, sample in heights.items():
        h = sample["height.npy"].astype(np.float32)
        assert h.shape == (32, 32)
        meta = images[key]["json"]
        valid = valid_mask(32, meta["sat_size"], tuple(meta[f"sat_valid_{k}"] for k in ("x0", "y0", "x1", "y1")))
        padded += int(valid.sum() < valid.size)
        assert h[valid].min() == pytest.approx(-3.0, abs=1e-2)
        assert h[valid].max() == pytest.approx(10.0, abs=1e-2)
        assert sample["height_layer.npy"].shape == (41, 41)
    assert padded >= 16  # 76.8 m crops: the smaller tiles of three of the four cities leave padding
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["fields"]["height.npy"]["anchor_m"] == -3.0


@pytest.mark.slow
def test_recomputing_one_stage_leaves_the_others_byte_identical(featured, vigor_world, tiny_models,
                                                                  tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(featured[0], out)

    def snapshot(stage):
        tars = sorted((out / "shards" / stage).rglob("*.tar"))
        return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in tars}

    images, height = snapshot("images"), snapshot("height")
    dino_before = snapshot("dinov2")
    result = run_prepare(vigor_world, out, model_config(tiny_models, "dinov2.dtype=int8"),
                         stages=("dinov2",))
    assert snapshot("images") == images and snapshot("height") == height
    assert {p: b for p, (b, _) in snapshot("dinov2").items()} != {p: b for p, (b, _) in dino_before.items()}
    assert result.info["stages"] == list(STAGES)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["fields"]["grd_dino.npy"]["dtype"] == "int8" and "height.npy" in manifest["fields"]


def test_missing_or_wrong_weights_fail_before_any_work(vigor_world, tiny_models, tmp_path):
    config = model_config(tiny_models)
    config["dinov2"]["weights"] = str(tmp_path / "nope")
    with pytest.raises(ModelError, match="expected a DINOv2 weights folder"):
        run_prepare(vigor_world, tmp_path / "out", config, stages=STAGES)
    assert not (tmp_path / "out").exists()
    config["dinov2"]["weights"] = tiny_models["depth-anything"]
    with pytest.raises(ModelError, match="is not DINOv2"):
        run_prepare(vigor_world, tmp_path / "out", config, stages=STAGES)


def test_v2_checkpoint_with_v1_indices_is_refused(tiny_models, tmp_path):
    bad = tmp_path / "Depth-Anything-V2-Small-hf"
    shutil.copytree(tiny_models["depth-anything"], bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["backbone_config"]["out_indices"] = [5, 6, 7, 8]
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match="V1 backbone out_indices"):
        check_depth_anything(bad)


@pytest.mark.slow
def test_non_finite_outputs_are_quarantined(vigor_world, tiny_models, tmp_path):
    from safetensors.torch import load_file, save_file

    broken = tmp_path / "dinov2-nan"
    shutil.copytree(tiny_models["dinov2"], broken)
    weights = load_file(broken / "model.safetensors")
    name = next(k for k in weights if k.endswith("layernorm.weight"))
    weights[name] = torch.full_like(weights[name], float("nan"))
    save_file(weights, broken / "model.safetensors", metadata={"format": "pt"})
    config = model_config(tiny_models)
    config["dinov2"]["weights"] = str(broken)
    result = run_prepare(vigor_world, tmp_path / "out", config, stages=("images", "dinov2"))
    assert result.by_reason == {"non_finite_output": 32}
    c = result.counts
    assert c["input"] == c["written"] + c["quarantined"] and c["written"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("first,second", [("dinov2", "height"), ("height", "dinov2")])
def test_a_stage_added_later_keeps_the_first_ones_facts_and_bytes(vigor_world, tiny_models, tmp_path, first, second):
    """`--stages images,A --A weights`, then `--stages images,B --B weights` into the same folder, as a
    user adds a stage: only B's inputs given the second time, A carried over as it was made."""
    flags = {"dinov2": ("--dinov2", tiny_models["dinov2"]), "height": ("--depth-model", tiny_models["depth-anything"])}
    out = tmp_path / "ds"
    sets = [a for s in (*SMALL, *MODEL_SMALL) for a in ("--set", s)]

    def prepare_cli(stage: str) -> None:
        run = subprocess.run([str(Path(sys.executable).parent / "pipeline"), "prepare", "--dataset", "vigor",
                              "--root", str(vigor_world), "--out", str(out), "--workers", "1", "--no-progress",
                              "--stages", f"images,{stage}", *flags[stage], *sets], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr

    prepare_cli(first)
    before = json.loads((out / "manifest.json").read_text())
    kept = {p: p.read_bytes() for stage in ("images", first) for p in sorted((out / "shards" / stage).rglob("*.tar"))}
    prepare_cli(second)
    after = json.loads((out / "manifest.json").read_text())
    assert after["stages"] == ["images", *sorted((first, second), key=STAGES.index)]
    assert {p: p.read_bytes() for p in kept} == kept
    first_fields = {k: v for k, v in before["fields"].items() if v["stage"] == first}
    assert {k: after["fields"][k] for k in first_fields} == first_fields  # weights hash, dtype, fidelity
    assert after["config"][first] == before["config"][first]
    assert {f["stage"] for f in after["fields"].values()} == set(STAGES)
    report = verify(str(out / "manifest.json"))
    assert report.ok, report.problems
    written = after["counts"]["written"]  # distinct samples, each stage holding all of them
    assert report.samples == written and report.stages == dict.fromkeys(after["stages"], written)
    run = subprocess.run([str(Path(sys.executable).parent / "pipeline"), "verify", str(out / "manifest.json")],
                         capture_output=True, text=True)
    assert f"verify: {written} samples (images {written}, " in run.stdout


@pytest.mark.slow
def test_a_byte_cap_cuts_every_stage_into_parts_near_it(vigor_world, tiny_models, tmp_path):
    """``shard_bytes``: each stage's tars stay near the cap (a sample is never split), the parts of a
    stage together hold its shard, and the stream, verify and inspect read them as one shard."""
    from pipeline.storage.dataset import open_dataset, read_sample
    from pipeline.stream import open_stream

    cap = 48_000
    out = tmp_path / "capped"
    run_prepare(vigor_world, out, model_config(tiny_models, f"shard_bytes={cap}", "shard_size=8"), stages=STAGES)
    manifest = json.loads((out / "manifest.json").read_text())
    by_stage: dict[str, list[dict]] = {}
    for entry in manifest["shards"]:
        by_stage.setdefault(entry["stage"], []).append(entry)
    per_sample = {stage: sum(e["bytes"] for e in es) / sum(e["nsamples"] for e in es) for stage, es in by_stage.items()}
    for stage, entries in by_stage.items():
        assert all(e["bytes"] <= cap + 2 * per_sample[stage] + 10240 for e in entries), stage  # one sample past at most
        for name in {e["name"] for e in entries}:
            parts = sorted((e for e in entries if e["name"] == name), key=lambda e: e.get("part", 0))
            assert [e.get("part", 0) for e in parts] == list(range(len(parts)))
            assert all(e["bytes"] + 2 * per_sample[stage] > cap for e in parts[:-1]), (stage, name)  # cut when full
    heavy = max(per_sample, key=per_sample.get)
    assert len(by_stage[heavy]) > len({e["name"] for e in by_stage[heavy]})  # the heaviest stage has parts
    assert verify(str(out / "manifest.json")).ok
    keys = [k for b in open_stream(str(out / "manifest.json"), "all", fields=("grd_dino", "height", "meta"),
                                   batch_size=4) for k in b["key"]]
    assert sorted(keys) == sorted(r["key"] for r in manifest_rows(out)) and len(set(keys)) == len(keys)
    last = sorted(keys)[-1]
    sample = read_sample(open_dataset(str(out / "manifest.json")), last)
    assert {"grd_dino.npy", "height.npy", "pano.jpg"} <= set(sample)


def manifest_rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "index.parquet").to_pylist()
