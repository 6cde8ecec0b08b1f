"""Write a synthetic world in VIGOR's exact on-disk layout (docs/source-formats.md).

Per city: ``<City>/panorama/<panoid>,<lat>,<lon>,.jpg`` (2048 x 1024, north at the centre
column), ``<City>/satellite/satellite_<lat>_<lon>.png`` (640 x 640, zoom 20, north up, on VIGOR's
tile grid), and the split files under ``splits/`` and ``splits__corrected/`` with 13-field label
lines (positive + 3 semi-positives). The true scene goes to ``_synth/`` for tests.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.storage.output_guard import claim_output
from pipeline.synth.city import build_city, street_positions
from pipeline.synth.common import SCENES, panoid, run_pool, save_scene, write_lines
from pipeline.synth.render import render_ortho, render_panorama
from pipeline.synth.world import VIGOR_CITY_LON, WorldFrame, latitude_for_gsd
from viewbridge import geometry

CITIES = ("NewYork", "Seattle", "SanFrancisco", "Chicago")
PANO_W, PANO_H, TILE = 2048, 1024, 640


@dataclass
class Camera:
    city: str
    panoid: str
    lat: float
    lon: float
    east: float
    north: float
    height: float

    @property
    def filename(self) -> str:
        return f"{self.panoid},{self.lat:.6f},{self.lon:.6f},.jpg"


def _tile_name(lat: float, lon: float) -> str:
    return f"satellite_{lat!r}_{lon!r}.png"


def _tile_latlon(city: str, frame: WorldFrame, i: int, j: int):
    return (frame.lat0 + i * geometry.VIGOR_LAT_STEP, frame.lon0 + j * geometry.VIGOR_LON_STEP[city])


def _label_tiles(city: str, frame: WorldFrame, cam: Camera):
    """The positive (nearest tile centre) and 3 semi-positives (the rest of the 2 x 2 block)."""
    fi = (cam.lat - frame.lat0) / geometry.VIGOR_LAT_STEP
    fj = (cam.lon - frame.lon0) / geometry.VIGOR_LON_STEP[city]
    i0, j0 = int(np.floor(fi)), int(np.floor(fj))
    corners = [(i0 + a, j0 + b) for a in (0, 1) for b in (0, 1)]
    corners.sort(key=lambda ij: (ij[0] - fi) ** 2 + (ij[1] - fj) ** 2)
    return corners


def _render_pano(job):
    city, east, north, height, path, quality, (pano_h, pano_w) = job
    r = render_panorama(SCENES[city], east, north, height, pano_w, pano_h)
    cv2.imwrite(path, r.image, [cv2.IMWRITE_JPEG_QUALITY, quality])


def _render_tile(job):
    city, frame, lat, lon, path = job
    east, north = frame.tile_pixel_grid(lat, lon, TILE)
    cv2.imwrite(path, render_ortho(SCENES[city], east, north))


def write_vigor_world(out: str | Path, panoramas: int = 200, seed: int = 0, workers: int = 2,
                      cities: tuple[str, ...] = CITIES, jpeg_quality: int = 95,
                      test_fraction: float = 0.5, pano_size: tuple[int, int] = (PANO_H, PANO_W),
                      neighbour_tiles: bool = False) -> dict:
    """Render a VIGOR-layout world with ``panoramas`` cameras spread over ``cities``.

    The satellite folder holds the tiles the labels name; with ``neighbour_tiles`` also every tile
    of the grid next to one of them, as VIGOR's folder covers its area (what ``sat.fill: mosaic`` reads).
    Returns the counts and the rendered scenes (for exact renders).

    ``test_fraction`` of each city's panoramas go to the same-area test list (VIGOR: half).
    ``pano_size`` (height, width): VIGOR's 1024 x 2048 unless a test needs many panoramas fast;
    prepare such a world with ``source_sizes.pano`` set to the same size.
    """
    out = Path(out)
    claim_output(out, "synth")  # never over someone else's root (a real download's label files)
    truth = {"layout": "vigor", "seed": seed, "cities": {}, "panoramas": []}
    pano_jobs, tile_jobs = [], []
    per_city = np.array_split(np.arange(panoramas), len(cities))
    for c_idx, city in enumerate(cities):
        rng = np.random.default_rng([seed, c_idx])
        count = len(per_city[c_idx])
        frame = WorldFrame(latitude_for_gsd(geometry.VIGOR_GSD[city]), VIGOR_CITY_LON[city])
        half = 20.0 + 6.0 * np.sqrt(max(count, 1))  # camera area grows with the count
        scene = build_city(rng, (-half - 110, half + 110, -half - 110, half + 110))
        SCENES[city] = scene
        cams = []
        for east, north in street_positions(rng, scene, (-half, half, -half, half), count):
            lat, lon = frame.to_latlon(east, north)
            lat, lon = round(float(lat), 6), round(float(lon), 6)  # as written in the file name
            e, n = frame.to_enu(lat, lon)
            cams.append(Camera(city, panoid(rng), lat, lon, float(e), float(n),
                               float(rng.uniform(2.0, 3.0))))
        (out / city / "panorama").mkdir(parents=True, exist_ok=True)
        (out / city / "satellite").mkdir(parents=True, exist_ok=True)
        tiles, lines, grid = {}, [], set()
        for cam in cams:
            fields = [cam.filename]
            for i, j in _label_tiles(city, frame, cam):
                lat, lon = _tile_latlon(city, frame, i, j)
                name = _tile_name(lat, lon)
                tiles[name] = (lat, lon)
                grid.add((i, j))
                d_row, d_col = geometry.mercator_delta(cam.lat, cam.lon, lat, lon)
                fields += [name, f"{round(d_row):.1f}", f"{round(d_col):.1f}"]
            lines.append(" ".join(fields))
            pano_jobs.append((city, cam.east, cam.north, cam.height,
                              str(out / city / "panorama" / cam.filename), jpeg_quality, pano_size))
            truth["panoramas"].append({**cam.__dict__, "file": cam.filename, "yaw": 0.0})
        if neighbour_tiles:
            for i, j in {(i + a, j + b) for i, j in grid for a in (-1, 0, 1) for b in (-1, 0, 1)}:
                lat, lon = _tile_latlon(city, frame, i, j)
                tiles[_tile_name(lat, lon)] = (lat, lon)
        for name, (lat, lon) in sorted(tiles.items()):
            tile_jobs.append((city, frame, lat, lon, str(out / city / "satellite" / name)))
        _write_splits(out, city, lines, sorted(tiles), rng, test_fraction)
        truth["cities"][city] = {"lat0": frame.lat0, "lon0": frame.lon0, "gsd0": frame.gsd0}
        save_scene(out, city, scene)
    scenes = dict(SCENES)
    run_pool([(_render_tile, j) for j in tile_jobs] + [(_render_pano, j) for j in pano_jobs], workers)
    (out / "_synth").mkdir(exist_ok=True)
    (out / "_synth" / "truth.json").write_text(json.dumps(truth, indent=1))
    return {"panoramas": len(pano_jobs), "satellite": len(tile_jobs), "cities": list(cities), "scenes": scenes}


def _write_splits(out: Path, city: str, lines: list[str], tiles: list[str], rng,
                  test_fraction: float) -> None:
    """Same-area train/test lists, cross-area 'all' lists, and the tile list, in both label folders."""
    order = rng.permutation(len(lines))
    n_train = int(len(lines) * (1.0 - test_fraction))
    train = [lines[i] for i in sorted(order[:n_train])]
    test = [lines[i] for i in sorted(order[n_train:])]
    original = [_as_integer_deltas(line) for line in lines]
    for folder, suffix, convert in (("splits", "", _as_integer_deltas),
                                    ("splits__corrected", "__corrected", lambda s: s)):
        base = out / folder / city
        write_lines(base / "satellite_list.txt", tiles)
        write_lines(base / f"same_area_balanced_train{suffix}.txt", [convert(s) for s in train])
        write_lines(base / f"same_area_balanced_test{suffix}.txt", [convert(s) for s in test])
        write_lines(base / f"pano_label_balanced{suffix}.txt",
                     original if not suffix else lines)


def _as_integer_deltas(line: str) -> str:
    """The original label files write integer deltas; the corrected ones write floats."""
    f = line.split()
    for k in (2, 3, 5, 6, 8, 9, 11, 12):
        f[k] = str(int(float(f[k])))
    return " ".join(f)
