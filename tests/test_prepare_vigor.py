"""End-to-end `prepare` on a synthetic VIGOR world: labels, alignment, contract, determinism."""

import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.commands.verify import verify
from pipeline.storage.manifest import load_manifest
from pipeline.storage.members import decode_member
from pipeline.storage.shards import iter_samples
from pipeline.synth.world import WorldFrame
from tests.conftest import run_prepare, shard_bytes, small_config
from viewbridge import geometry


@pytest.fixture(scope="module")
def prepared(small_prepared):
    return small_prepared


def _samples(out):
    for shard in sorted((out / "shards").rglob("*.tar")):
        with open(shard, "rb") as f:
            for key, members in iter_samples(f):
                yield key, {ext: decode_member(ext, data) for ext, data in members.items()}


def _skyline(image: np.ndarray) -> np.ndarray:
    """Elevation-independent skyline: per column, the first row from the top that is not sky."""
    b, g, r = (image[..., c].astype(int) for c in range(3))
    sky = (b > 150) & (b - r > 15) & (g > 120)
    return np.argmax(~sky, axis=0)


def _true_skyline(boxes, cam_e, cam_n, cam_h, width, height):
    """Rows of the true skyline from the scene's boxes (an independent ray-box computation)."""
    az = np.radians((np.arange(width) + 0.5) / width * 360 - 180)
    de, dn = np.sin(az)[:, None], np.cos(az)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (boxes[:, 0] - cam_e) / de, (boxes[:, 1] - cam_e) / de
        t3, t4 = (boxes[:, 2] - cam_n) / dn, (boxes[:, 3] - cam_n) / dn
    t_in = np.maximum(np.fmin(t1, t2), np.fmin(t3, t4))
    t_out = np.minimum(np.fmax(t1, t2), np.fmax(t3, t4))
    hit = (t_in < t_out) & (t_in > 0)
    top = np.where(hit, np.degrees(np.arctan2(boxes[:, 4] - cam_h, t_in)), -90).max(axis=1)
    top = np.maximum(top, 0.0)
    return np.floor((0.5 - top / 180) * height).astype(int)


def test_contract_outputs_exist_and_counts_add_up(prepared):
    out, result = prepared
    manifest = load_manifest(str(out / "manifest.json"))
    counts = manifest["counts"]
    assert counts["input"] == counts["written"] + counts["quarantined"] == 32
    assert pq.read_table(out / "index.parquet").num_rows == counts["written"]
    assert pq.read_table(out / "quarantine.parquet").num_rows == counts["quarantined"]
    assert verify(str(out / "manifest.json")).ok
    index = pq.read_table(out / "index.parquet").to_pylist()
    assert len({r["key"] for r in index}) == len(index) and all("." not in r["key"] for r in index)


def test_every_split_is_a_union_of_whole_shards(prepared):
    out, _ = prepared
    manifest = load_manifest(str(out / "manifest.json"))
    index = pq.read_table(out / "index.parquet").to_pylist()
    groups_of = {s["url"]: s["group"] for s in manifest["shards"]}
    for split, groups in manifest["splits"].items():
        protocol, role = split.split("/")
        members = {r["key"] for r in index if r[protocol] == role}
        in_shards = {r["key"] for r in index if groups_of[r["shard"]] in groups}
        assert members == in_shards, split
    same_train = {r["key"] for r in index if r["same_area"] in ("train", "val")}
    same_test = {r["key"] for r in index if r["same_area"] == "test"}
    assert same_train and same_test and not same_train & same_test
    assert {r["city"] for r in index if r["cross_area"] == "test"} == {"SanFrancisco", "Chicago"}


def test_camera_matches_true_camera_within_one_pixel(prepared, truth):
    out, _ = prepared
    cams = {p["panoid"]: p for p in truth["panoramas"]}
    config = small_config()
    checked = 0
    for key, sample in _samples(out):
        meta = sample["json"]
        cam = cams[meta["pano_name"].split(",")[0]]
        frame = WorldFrame(truth["cities"][meta["city"]]["lat0"], truth["cities"][meta["city"]]["lon0"])
        cam_lat, cam_lon = frame.to_latlon(cam["east"], cam["north"])
        tile_lat, tile_lon = (float(v) for v in meta["sat_name"][10:-4].split("_"))
        cx, cy = geometry.latlon_to_mercator_px(cam_lat, cam_lon)
        tx, ty = geometry.latlon_to_mercator_px(tile_lat, tile_lon)
        scale, offset = geometry.centred_crop_transform(640, geometry.VIGOR_GSD[meta["city"]],
                                                        config["sat"]["size"], config["sat"]["gsd"])
        true_x, true_y = scale * (cx - tx + 320) + offset, scale * (cy - ty + 320) + offset
        assert abs(meta["cam_x"] - true_x) < 1.0 and abs(meta["cam_y"] - true_y) < 1.0, key
        assert meta["gsd"] == config["sat"]["gsd"]
        checked += 1
    assert checked == 32


def test_panorama_north_stays_at_centre_column(prepared, truth, vigor_world):
    out, _ = prepared
    cams = {p["panoid"]: p for p in truth["panoramas"]}
    for n, (_, sample) in enumerate(_samples(out)):
        if n >= 6:
            break
        meta, pano = sample["json"], sample["pano.jpg"]
        cam = cams[meta["pano_name"].split(",")[0]]
        boxes = np.load(vigor_world / "_synth" / f"{meta['city']}_scene.npz")["boxes"]
        h, w = pano.shape[:2]
        seen = _skyline(pano)
        expected = _true_skyline(boxes, cam["east"], cam["north"], cam["height"], w, h)
        errors = [np.mean(np.abs(np.roll(seen, s) - expected)) for s in range(-w // 2, w // 2)]
        assert int(np.argmin(errors)) - w // 2 == 0  # no roll: north at the centre column
        assert np.median(np.abs(seen - expected)) <= 1.0  # the skyline matches to a row


def test_same_input_gives_byte_identical_shards(prepared, vigor_world, tmp_path):
    out, _ = prepared
    again = tmp_path / "again"
    run_prepare(vigor_world, again, workers=1)
    assert shard_bytes(again) == shard_bytes(out)
    a = json.loads((out / "manifest.json").read_text())
    b = json.loads((again / "manifest.json").read_text())
    assert a["shards"] == b["shards"]


@pytest.mark.slow
def test_real_dask_scheduler_and_workers(prepared, vigor_world, dask_cluster, tmp_path):
    out, _ = prepared
    remote = tmp_path / "remote"
    result = run_prepare(vigor_world, remote, scheduler=dask_cluster)
    assert result.counts["written"] == 32
    assert shard_bytes(remote) == shard_bytes(out)


def test_stored_sizes_follow_config(prepared):
    out, _ = prepared
    key, sample = next(_samples(out))
    assert sample["pano.jpg"].shape == (128, 256, 3)
    assert sample["sat.png"].shape == (128, 128, 3)
    row = sample["json"]
    assert row["sat_valid_x0"] > 0  # 0.6 m x 128 px = 76.8 m > a 640-px tile: padded
    assert np.all(sample["sat.png"][:, : int(row["sat_valid_x0"]) - 1] == 0)


def test_index_is_readable_without_our_code(prepared):
    out, _ = prepared
    table = pq.read_table(io.BytesIO((out / "index.parquet").read_bytes()))
    for column in ("key", "shard", "group", "city", "lat", "lon", "cam_x", "cam_y", "gsd", "yaw"):
        assert column in table.column_names
