"""Pixel matches from the model's BEV matching probabilities (paper Sec. 3.4, Tab. 3).

A BEV match (ground cell g, satellite cell s) becomes a pixel pair: the ground cell's centre is
lifted to the Surface Model's predicted height at g and projected into the stored panorama; the
satellite cell's centre maps into the stored crop through the crop's GSD.

Selection of the top-N (the paper: "the highest-similarity correspondences"):
- ``all``: the N largest entries of the refined probability matrix; one ground cell may appear
  with several satellite cells (the literal reading, the default);
- ``unique-ground``: each ground cell's best satellite cell only, then the N best ground cells.
Ties are broken by the flat index (ground cell row-major, then satellite cell): the same model
gives the same matches on any machine.
"""

from __future__ import annotations

import numpy as np

from viewbridge import geometry
from viewbridge.errors import UserError

POLICIES = ("all", "unique-ground")


def top_matches(probs: np.ndarray, n: int, policy: str = "all") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ground cell, satellite cell, probability) of the top ``n`` matches of a (N², N²) matrix,
    best first, ties broken by the smaller flat index."""
    if policy not in POLICIES:
        raise UserError(f"match policy {policy!r}: expected one of {', '.join(POLICIES)}")
    n2 = probs.shape[1]
    if policy == "unique-ground":
        best_sat = probs.argmax(1)  # argmax keeps the first (smallest) index among equals
        scores = probs[np.arange(probs.shape[0]), best_sat]
        ground = top_indices(scores, n)
        return ground, best_sat[ground], scores[ground]
    flat = probs.reshape(-1)
    chosen = top_indices(flat, n)
    return chosen // n2, chosen % n2, flat[chosen]


def top_indices(values: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` largest values, best first, equal values in index order (exact: every
    candidate at the n-th value is sorted, not only those a partition happened to keep)."""
    n = min(n, values.size)
    if n == 0:
        return np.zeros(0, np.int64)
    kth = np.partition(values, values.size - n)[values.size - n]
    candidates = np.flatnonzero(values >= kth)
    order = np.lexsort((candidates, -values[candidates]))
    return candidates[order[:n]]


def lifted_ground_points(ground: np.ndarray, height_m: np.ndarray, bev_n: int, extent_m: float) -> np.ndarray:
    """(K, 3) camera-frame (east, north, up) points of ground cells at their predicted heights."""
    grid = geometry.bev_grid(bev_n, extent_m).reshape(-1, 2)
    return np.concatenate([grid[ground], height_m[ground, None]], 1)


def pixel_pairs(ground: np.ndarray, satellite: np.ndarray, height_m: np.ndarray, bev_n: int, extent_m: float,
                pano_wh: tuple[int, int], sat_size: int, gsd: float) -> tuple[np.ndarray, np.ndarray]:
    """(ground pixels (K, 2) in the stored panorama, satellite pixels (K, 2) in the stored crop)."""
    points = lifted_ground_points(ground, height_m, bev_n, extent_m)
    gx, gy = geometry.ray_to_pano_pixel(points, pano_wh[0], pano_wh[1])  # camera frame: centre column forward
    # the nadir (the camera's own cell, below it) is y = H: it goes to the bottom row, in the stored dtype
    ground_xy = np.stack([geometry.stored_pixel(gx, pano_wh[0], wrap=True), geometry.stored_pixel(gy, pano_wh[1])], 1)
    grid = geometry.bev_grid(bev_n, extent_m).reshape(-1, 2)
    sx, sy = geometry.enu_to_sat_pixel(grid[satellite, 0], grid[satellite, 1], sat_size / 2, sat_size / 2, gsd)
    return ground_xy, np.stack([geometry.stored_pixel(sx, sat_size), geometry.stored_pixel(sy, sat_size)], 1)
