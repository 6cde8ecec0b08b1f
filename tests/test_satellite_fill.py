"""What fills a VIGOR crop beyond its tile (``sat.fill: pad | mosaic``) and FG2's whole-tile resize
(``sat.fit: tile``): against the synthetic world's exact render at every crop pixel."""

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.prepare.sources.vigor_tiles import TileGrid, tile_centre
from pipeline.settings.config import load_config
from pipeline.stages.satellite import gsd_crop
from pipeline.storage.members import decode_member
from pipeline.storage.shards import iter_samples
from pipeline.synth.render import render_ortho
from pipeline.synth.vigor_layout import write_vigor_world
from pipeline.synth.world import WorldFrame
from tests.conftest import run_prepare
from viewbridge import geometry

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PANO = ("source_sizes.pano=[128,256]", "pano.height=64", "pano.width=128", "shard_size=50")


@pytest.fixture(scope="module")
def tiled_world(tmp_path_factory):
    """Seattle (its 64.5 m tiles cover about 72 % of a 75.6 m crop) with VIGOR's whole tile grid."""
    root = tmp_path_factory.mktemp("tiled_world")
    info = write_vigor_world(root, panoramas=6, seed=4, workers=2, cities=("Seattle",), pano_size=(128, 256),
                             neighbour_tiles=True)
    return root, info["scenes"]


def _crops(out):
    rows = {r["key"]: r for r in pq.read_table(out / "index.parquet").to_pylist()}
    for shard in sorted((out / "shards").rglob("*.tar")):
        with open(shard, "rb") as f:
            for key, members in iter_samples(f):
                yield rows[key], decode_member("sat.png", members["sat.png"])


def _exact_render(root, scenes, row) -> np.ndarray:
    """The world's orthophoto at the crop's pixel centres, from the tile's name and the crop's GSD."""
    city = json.loads((root / "_synth" / "truth.json").read_text())["cities"][row["city"]]
    frame = WorldFrame(city["lat0"], city["lon0"])
    cx, cy = geometry.latlon_to_mercator_px(*tile_centre(row["sat_name"]))
    x0, y0 = frame.origin_px
    size, scale = row["sat_size"], row["src_gsd"] / row["gsd"]
    offs = (np.arange(size) + 0.5 - size / 2) / scale  # tile px from the tile centre
    east, north = np.meshgrid((cx + offs - x0) * frame.gsd0, -(cy + offs - y0) * frame.gsd0)
    return render_ortho(scenes[row["city"]], east, north)


def test_a_mosaicked_crop_is_the_world_where_the_padded_crop_is_black(tiled_world, tmp_path):
    tiled_world, scenes = tiled_world
    out = tmp_path / "mosaic"
    result = run_prepare(tiled_world, out, load_config("vigor", overrides=(*PANO, "sat.fill=mosaic")))
    assert result.counts["written"] == 6
    for row, crop in _crops(out):
        tile = cv2.imread(str(tiled_world / "Seattle" / "satellite" / row["sat_name"]))
        padded = gsd_crop(tile, row["src_gsd"], (row["src_cam_x"], row["src_cam_y"]), row["sat_size"], row["gsd"])
        x0, y0, x1, y1 = (int(round(v)) for v in padded.geometry.valid_box)
        beyond = np.ones(crop.shape[:2], bool)
        beyond[y0 - 1:y1 + 1, x0 - 1:x1 + 1] = False  # the tile, and the pixels its edge blends into
        assert beyond.mean() > 0.25 and np.all(padded.image[beyond] == 0)
        exact = _exact_render(tiled_world, scenes, row).astype(int)
        assert exact[beyond].mean() > 30  # the world is not black there
        inside_err = np.abs(padded.image.astype(int) - exact)[~beyond].mean()  # resampling alone
        beyond_err = np.abs(crop.astype(int) - exact)[beyond].mean()
        assert beyond_err < 1.5 * inside_err + 2, (beyond_err, inside_err)
        assert np.array_equal(crop[y0 + 1:y1 - 1, x0 + 1:x1 - 1], padded.image[y0 + 1:y1 - 1, x0 + 1:x1 - 1])
        assert (row["sat_valid_x0"], row["sat_valid_y0"], row["sat_valid_x1"], row["sat_valid_y1"]) == (0, 0, 630, 630)
        assert row["sat_real_fraction"] == 1.0


@pytest.mark.slow
def test_the_padded_crop_reports_how_much_is_real_imagery(tiled_world, tmp_path):
    out = tmp_path / "pad"
    run_prepare(tiled_world[0], out, load_config("vigor", overrides=PANO))
    for row, _ in _crops(out):
        box = (row["sat_valid_x1"] - row["sat_valid_x0"]) * (row["sat_valid_y1"] - row["sat_valid_y0"]) / 630**2
        assert row["sat_real_fraction"] == pytest.approx(box)
        assert row["sat_real_fraction"] == pytest.approx((640 * 0.100817 / 75.6) ** 2, abs=1e-3)  # 72.7 %


@pytest.mark.slow
def test_fg2_whole_tile_fit_is_the_tile_resized_to_the_crop(tiled_world, tmp_path):
    """FG2's satellite input: the 640-px tile resized to 630 px, so the GSD is the city's x 640 / 630."""
    tiled_world = tiled_world[0]
    out = tmp_path / "fg2"
    run_prepare(tiled_world, out, load_config("vigor", path=str(CONFIGS / "vigor-fg2.yaml"), overrides=PANO))
    for row, crop in _crops(out):
        assert row["gsd"] == pytest.approx(0.100817 * 640 / 630)
        assert (row["sat_valid_x0"], row["sat_valid_x1"]) == (0, 630)
        tile = cv2.imread(str(tiled_world / "Seattle" / "satellite" / row["sat_name"]))
        resized = cv2.resize(tile, (630, 630), interpolation=cv2.INTER_LINEAR)  # the same sample points
        assert np.abs(crop.astype(int) - resized).max() <= 1  # OpenCV's two fixed-point paths round apart
        # VIGOR's label formula, scaled as FG2 scales it: row_offset / 640 * 630
        assert row["cam_x"] == pytest.approx(row["src_cam_x"] * 630 / 640)


def test_a_tile_grid_finds_the_ring_a_crop_reaches_nearest_first():
    lat0, lon0, step = 47.6, -122.33, geometry.VIGOR_LON_STEP["Seattle"]
    names = [f"satellite_{lat0 + i * geometry.VIGOR_LAT_STEP!r}_{lon0 + j * step!r}.png"
             for i in range(-2, 3) for j in range(-2, 3)] + ["satellite_list.txt", "satellite_nan_1.png"]
    grid = TileGrid(names)
    centre = names[12]
    reach = 75.6 / 2 / geometry.VIGOR_GSD["Seattle"]  # a 75.6 m crop, in tile px
    found = grid.neighbours(centre, reach)
    assert len(found) == 8  # the ring: the next ring's centres are 725 px away, beyond 375 + 320
    assert {round(abs(dx) / 300) + round(abs(dy) / 300) for _, dx, dy in found[:4]} == {1}  # edges first
    assert all(abs(dx) < 400 and abs(dy) < 400 for _, dx, dy in found)
    assert tile_centre("satellite_nan_1.png") is None and grid.neighbours("satellite_list.txt", reach) == []


def test_mosaic_is_refused_for_dressd(dressd_world, tmp_path):
    from pipeline.prepare.sources import dressd
    from pipeline.settings.config_schema import ConfigError

    with pytest.raises(ConfigError, match="sat.fill=mosaic: only VIGOR's tiles"):
        dressd.read(str(dressd_world), load_config("dressd", overrides=("sat.fill=mosaic",)))
