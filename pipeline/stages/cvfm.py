"""CVFM correspondence fields: every valid ground (depth) pixel -> its satellite pixel.

Coordinates follow DATA_CONTRACT.md: the ground point of depth pixel (i, j) is the stored
panorama point ((j + 0.5) W / w, (i + 0.5) H / h); its satellite point is in the stored
satellite crop. Stored as ``cvfm.npz``: ``sat_xy_dpx`` int16 (h, w, 2) in tenths of a pixel
(0.05 px rounding), zero where invalid, and ``valid`` uint8 (h, w).
"""

from __future__ import annotations

import io

import numpy as np

from viewbridge import geometry

DECI = 10.0
HIST_EDGES_M = (0, 5, 10, 15, 20, 25, 30)


def depth_grid(h: int, w: int, pano_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Stored-panorama coordinates of the depth pixels' centres."""
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    return (j + 0.5) * pano_wh[0] / w, (i + 0.5) * pano_wh[1] / h


def correspondence_field(range_m: np.ndarray, pano_wh: tuple[int, int], cam_xy: tuple[float, float],
                         gsd: float, sat_size: int, max_distance_m: float, yaw_deg: float = 0.0):
    """(sat_x, sat_y, horizontal distance, valid) on the depth grid; NaN ranges are invalid."""
    x, y = depth_grid(*range_m.shape, pano_wh)
    finite = np.isfinite(range_m)
    sx, sy, dist = geometry.pano_to_sat(x, y, np.where(finite, range_m, 0.0), pano_wh, cam_xy, gsd,
                                        yaw_deg)
    valid = finite & (dist <= max_distance_m) & (sx >= 0) & (sx < sat_size) & (sy >= 0) & (sy < sat_size)
    return sx, sy, dist, valid


def encode_field(sx: np.ndarray, sy: np.ndarray, valid: np.ndarray) -> bytes:
    xy = np.stack([sx, sy], -1) * DECI
    xy = np.where(valid[..., None], np.round(xy), 0).astype(np.int16)
    buf = io.BytesIO()
    np.savez_compressed(buf, sat_xy_dpx=xy, valid=valid.astype(np.uint8))
    return buf.getvalue()


def decode_field(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """(sat_xy float32 (h, w, 2), valid bool (h, w)) from the decoded npz members."""
    return arrays["sat_xy_dpx"].astype(np.float32) / DECI, arrays["valid"].astype(bool)


def field_stats(dist: np.ndarray, valid: np.ndarray) -> dict:
    hist, _ = np.histogram(dist[valid], bins=HIST_EDGES_M)
    return {"valid_fraction": float(valid.mean()), "valid_pixels": int(valid.sum()),
            "distance_hist": [int(v) for v in hist], "distance_hist_edges_m": list(HIST_EDGES_M)}
