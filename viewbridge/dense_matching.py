"""Dense correspondences from ground depth and a pose (paper, supplementary "Dense Cross-View Matching").

Depth Anything's ground depth is known up to scale. The scale is fitted from the sparse top-30
matches: each match's ground pixel has the model's own 3-D point (its BEV cell lifted to the
predicted height), so ``scale = median(|point| / relative depth at that pixel)``. Every ground
pixel is then placed at ``scale * relative depth`` along its ray; points farther than
``max_depth_m`` (35 m, 3-D distance from the camera centre) are dropped, the rest are moved into
the satellite frame with the predicted pose (``p = R^T (q - t)``) and projected into the crop.

Depth conventions: ``disparity`` (Depth Anything V2 relative models: larger is nearer, depth
proportional to 1 / value) and ``depth`` (metric models: proportional to the value).
"""

from __future__ import annotations

import numpy as np

from viewbridge import geometry
from viewbridge.errors import UserError

CONVENTIONS = ("disparity", "depth")
MAX_DEPTH_M = 35.0


def relative_depth(values: np.ndarray, convention: str) -> np.ndarray:
    """Depth up to one scale factor from a depth model's output; NaN where it has none."""
    if convention not in CONVENTIONS:
        raise UserError(f"depth convention {convention!r}: expected one of {', '.join(CONVENTIONS)}")
    values = np.asarray(values, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = 1.0 / values if convention == "disparity" else values.copy()
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


def sample_at(image: np.ndarray, xy: np.ndarray, pano_wh: tuple[int, int]) -> np.ndarray:
    """Values of an (h, w) map over the stored panorama at panorama coordinates (K, 2), nearest cell."""
    h, w = image.shape
    j = np.clip(np.floor(xy[:, 0] * w / pano_wh[0]).astype(int), 0, w - 1)
    i = np.clip(np.floor(xy[:, 1] * h / pano_wh[1]).astype(int), 0, h - 1)
    return image[i, j]


def fit_scale(points_m: np.ndarray, grd_xy: np.ndarray, depth_rel: np.ndarray, pano_wh: tuple[int, int]) -> float:
    """Metres per unit of relative depth: the median over matches of |point| / depth (NaN if none)."""
    rel = sample_at(depth_rel, grd_xy, pano_wh)
    ratio = np.linalg.norm(points_m, axis=1) / rel
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    return float(np.median(ratio)) if ratio.size else float("nan")


def dense_field(depth_rel: np.ndarray, scale: float, r: np.ndarray, t: np.ndarray, pano_wh: tuple[int, int],
                sat_size: int, gsd: float, max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """(h, w, 2) satellite pixel of every pixel of a depth grid over the stored panorama; NaN where
    the depth is missing, beyond ``max_depth_m`` or the point falls outside the crop.

    ``r``, ``t``: the pose (``q = R p + t``, viewbridge.geometry) in the crop's metric frame.
    """
    h, w = depth_rel.shape
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    x, y = (j + 0.5) * pano_wh[0] / w, (i + 0.5) * pano_wh[1] / h
    depth = scale * depth_rel
    q = geometry.pano_points(x, y, depth, pano_wh[0], pano_wh[1])[..., :2]  # camera frame (east, north)
    p = np.einsum("ji,...j->...i", np.asarray(r, np.float64), q - np.asarray(t, np.float64))
    sx, sy = geometry.enu_to_sat_pixel(p[..., 0], p[..., 1], sat_size / 2, sat_size / 2, gsd)
    sx, sy = sx.astype(geometry.STORED_PIXEL_DTYPE), sy.astype(geometry.STORED_PIXEL_DTYPE)  # tested as stored
    with np.errstate(invalid="ignore"):
        keep = (depth <= max_depth_m) & (sx >= 0) & (sx < sat_size) & (sy >= 0) & (sy < sat_size)
    return np.where(keep[..., None], np.stack([sx, sy], -1), np.nan).astype(geometry.STORED_PIXEL_DTYPE)
