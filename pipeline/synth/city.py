"""A procedural city: textured ground with roads, box buildings of varied height, trees.

The world is a flat plane in local metres (east, north) with the up axis z. Everything that a
renderer needs is here: the boxes, a ground-colour raster, an ortho (top-down) raster with the
roofs painted in, and a height raster. Deterministic for a given numpy Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

RASTER_M = 0.125  # metres per raster cell
ROAD_SPACING_M = 72.0
ROAD_WIDTH_M = 14.0


@dataclass
class City:
    """Boxes are rows (e0, e1, n0, n1, height); kinds: 0 building, 1 tree."""

    boxes: np.ndarray
    kinds: np.ndarray
    facade_bgr: np.ndarray  # (N, 3) float32
    roof_bgr: np.ndarray  # (N, 3) float32
    origin_en: tuple[float, float]  # (east, north) of raster cell (0, 0)'s top-left corner
    ground: np.ndarray  # (rows, cols, 3) uint8 BGR, row 0 is north
    ortho: np.ndarray  # ground with roofs and tree crowns
    height: np.ndarray  # (rows, cols) float32 metres above ground
    road_offset: tuple[float, float]  # (east, north) of one road crossing

    def raster_xy(self, east: np.ndarray, north: np.ndarray):
        """Continuous raster coordinates (x, y) of world points."""
        return (east - self.origin_en[0]) / RASTER_M, (self.origin_en[1] - north) / RASTER_M

    def sample(self, raster: np.ndarray, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        """Bilinear sample of a raster at world points (any shape); edges are clamped."""
        x, y = self.raster_xy(np.asarray(east, np.float64), np.asarray(north, np.float64))
        shape, count = x.shape, x.size
        width = 4096  # cv2.remap wants maps smaller than 32767 on each side
        rows = max(-(-count // width), 1)
        maps = np.zeros((2, rows * width), np.float32)
        maps[0, :count] = x.ravel() - 0.5
        maps[1, :count] = y.ravel() - 0.5
        out = cv2.remap(raster, maps[0].reshape(rows, width), maps[1].reshape(rows, width),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(rows * width, *raster.shape[2:])[:count].reshape(*shape,
                                                                            *raster.shape[2:])


def _noise(rng: np.random.Generator, rows: int, cols: int, cells: list[int]) -> np.ndarray:
    """Smooth value noise in [-1, 1] summed over a few scales (cells = raster px per cell)."""
    out = np.zeros((rows, cols), np.float32)
    for k, cell in enumerate(cells):
        small = rng.uniform(-1, 1, (rows // cell + 2, cols // cell + 2)).astype(np.float32)
        big = cv2.resize(small, (cols + 2 * cell, rows + 2 * cell), interpolation=cv2.INTER_CUBIC)
        out += big[cell:cell + rows, cell:cell + cols] / (k + 1)
    return np.clip(out / 1.5, -1, 1)


def _road_mask(east: np.ndarray, north: np.ndarray, offset: tuple[float, float]):
    """Distance (m) to the nearest road centre line along each axis."""
    de = np.abs(np.mod(east - offset[0] + ROAD_SPACING_M / 2, ROAD_SPACING_M) - ROAD_SPACING_M / 2)
    dn = np.abs(np.mod(north - offset[1] + ROAD_SPACING_M / 2, ROAD_SPACING_M) - ROAD_SPACING_M / 2)
    return de, dn


def build_city(rng: np.random.Generator, bounds: tuple[float, float, float, float]) -> City:
    """A city covering bounds (e_min, e_max, n_min, n_max) in metres."""
    e_min, e_max, n_min, n_max = bounds
    cols = int(np.ceil((e_max - e_min) / RASTER_M))
    rows = int(np.ceil((n_max - n_min) / RASTER_M))
    offset = (float(rng.uniform(0, ROAD_SPACING_M)), float(rng.uniform(0, ROAD_SPACING_M)))
    east = e_min + (np.arange(cols) + 0.5) * RASTER_M
    north = n_max - (np.arange(rows) + 0.5) * RASTER_M
    de, dn = _road_mask(east[None, :], north[:, None], offset)
    half = ROAD_WIDTH_M / 2
    road = (de < half - 2.5) | (dn < half - 2.5)
    sidewalk = ((de < half) | (dn < half)) & ~road
    lane_e = (de < 0.12) & (np.mod(north[:, None], 6.0) < 3.0) & (dn >= half)
    lane_n = (dn < 0.12) & (np.mod(east[None, :], 6.0) < 3.0) & (de >= half)
    fine = _noise(rng, rows, cols, [8, 40, 160])
    grass = np.array([70, 140, 90], np.float32)
    plaza = np.array([150, 160, 170], np.float32)
    block_kind = _noise(rng, rows, cols, [400]) > 0.0
    ground = np.where(block_kind[..., None], grass, plaza)
    ground = np.where(road[..., None], np.float32([70, 72, 75]), ground)
    ground = np.where(sidewalk[..., None], np.float32([175, 180, 185]), ground)
    ground = np.where((lane_e | lane_n)[..., None], np.float32([235, 240, 240]), ground)
    ground = np.clip(ground * (1 + 0.18 * fine[..., None]), 0, 255).astype(np.uint8)

    boxes, kinds = _place_boxes(rng, bounds, offset)
    n = len(boxes)
    facade = rng.uniform(60, 220, (n, 3)).astype(np.float32)
    # roofs share their building's material (a darker shade), as real roofs and walls often do:
    # that is what lets a model relate what the street sees to what the satellite sees
    roof = facade * rng.uniform(0.75, 0.9, (n, 1)).astype(np.float32)
    facade[kinds == 1] = np.float32([40, 110, 50])
    roof[kinds == 1] = np.float32([30, 120, 45])
    city = City(boxes, kinds, facade, roof, (e_min, n_max), ground, ground.copy(),
                np.zeros((rows, cols), np.float32), offset)
    _paint_roofs(city, rng)
    return city


def _place_boxes(rng, bounds, offset):
    """Buildings on lots inside the blocks between roads; some lots hold trees instead."""
    e_min, e_max, n_min, n_max = bounds
    boxes, kinds = [], []
    setback = ROAD_WIDTH_M / 2 + 2.0
    first_e = offset[0] + np.floor((e_min - offset[0]) / ROAD_SPACING_M) * ROAD_SPACING_M
    first_n = offset[1] + np.floor((n_min - offset[1]) / ROAD_SPACING_M) * ROAD_SPACING_M
    for be in np.arange(first_e, e_max, ROAD_SPACING_M):
        for bn in np.arange(first_n, n_max, ROAD_SPACING_M):
            inner = ROAD_SPACING_M - 2 * setback
            lots = int(rng.integers(2, 4))
            lot = inner / lots
            for i in range(lots):
                for j in range(lots):
                    le, ln = be + setback + i * lot, bn + setback + j * lot
                    if rng.uniform() < 0.2:  # a few trees
                        for _ in range(int(rng.integers(1, 4))):
                            s = rng.uniform(2.5, 4.5)
                            ce, cn = rng.uniform(le + s, le + lot - s), rng.uniform(ln + s, ln + lot - s)
                            boxes.append((ce - s / 2, ce + s / 2, cn - s / 2, cn + s / 2,
                                          rng.uniform(4, 10)))
                            kinds.append(1)
                        continue
                    w, d = rng.uniform(0.5, 0.95, 2) * lot
                    ce, cn = le + rng.uniform(w / 2, lot - w / 2), ln + rng.uniform(d / 2, lot - d / 2)
                    height = float(np.exp(rng.uniform(np.log(3.0), np.log(40.0))))
                    boxes.append((ce - w / 2, ce + w / 2, cn - d / 2, cn + d / 2, height))
                    kinds.append(0)
    return np.asarray(boxes, np.float64).reshape(-1, 5), np.asarray(kinds, np.int8)


def _paint_roofs(city: City, rng: np.random.Generator) -> None:
    """Rasterise roofs (with a darker parapet) and tree crowns into the ortho and height rasters."""
    for k, (e0, e1, n0, n1, h) in enumerate(city.boxes):
        x0, y0 = city.raster_xy(np.array(e0), np.array(n1))
        x1, y1 = city.raster_xy(np.array(e1), np.array(n0))
        c0, r0 = max(int(round(float(x0))), 0), max(int(round(float(y0))), 0)
        c1, r1 = min(int(round(float(x1))), city.ortho.shape[1]), min(int(round(float(y1))),
                                                                       city.ortho.shape[0])
        if c1 <= c0 or r1 <= r0:
            continue
        colour = city.roof_bgr[k]
        patch = np.empty((r1 - r0, c1 - c0, 3), np.float32)
        patch[:] = colour
        if city.kinds[k] == 0:
            edge = 4
            patch[:edge] *= 0.7
            patch[-edge:] *= 0.7
            patch[:, :edge] *= 0.7
            patch[:, -edge:] *= 0.7
        else:
            patch *= 1 + 0.25 * rng.uniform(-1, 1, patch.shape[:2])[..., None]
        city.ortho[r0:r1, c0:c1] = np.clip(patch, 0, 255).astype(np.uint8)
        city.height[r0:r1, c0:c1] = h


def street_positions(rng: np.random.Generator, city: City, area, count: int) -> np.ndarray:
    """``count`` camera positions (east, north) on road centre lines (+-2 m) inside ``area``."""
    e_min, e_max, n_min, n_max = area
    points = np.column_stack([rng.uniform(e_min, e_max, count), rng.uniform(n_min, n_max, count)])
    along_east = rng.uniform(size=count) < 0.5  # snap north onto an east-west road, or vice versa
    axis = np.where(along_east, 1, 0)
    off = np.asarray(city.road_offset)[axis]
    coord = points[np.arange(count), axis]
    snapped = off + np.round((coord - off) / ROAD_SPACING_M) * ROAD_SPACING_M
    points[np.arange(count), axis] = snapped + rng.uniform(-2.0, 2.0, count)
    return points
