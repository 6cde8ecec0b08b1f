"""CVFM correspondence fields: every valid ground (depth) pixel -> its satellite pixel.

Coordinates follow docs/data-format.md: the ground point of depth pixel (i, j) is the stored
panorama point ((j + 0.5) W / w, (i + 0.5) H / h); its satellite point is in the stored
satellite crop. Stored as ``cvfm.npz`` (a standard npz, deflate level 1): ``sat_x_dpx`` and
``sat_y_dpx`` int16 (h, w) in tenths of a pixel (0.05 px rounding), zero where invalid, and
``valid`` uint8 (h, w). Separate x and y planes compress 25 % smaller and faster than (h, w, 2).
"""

from __future__ import annotations

import functools

import numpy as np

from viewbridge import geometry
from viewbridge.errors import UserError

DECI = 10.0
HIST_BIN_M = 5.0
HIST_EDGES_M = (0, 5, 10, 15, 20, 25, 30)


def depth_grid(h: int, w: int, pano_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Stored-panorama coordinates of the depth pixels' centres."""
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    return (j + 0.5) * pano_wh[0] / w, (i + 0.5) * pano_wh[1] / h


@functools.lru_cache(maxsize=8)
def ray_table(h: int, w: int, pano_wh: tuple[int, int], yaw_deg: float) -> tuple[np.ndarray, ...]:
    """(east, north, horizontal) components of the unit rays through the depth pixels (float32).

    The same rays as :func:`geometry.pano_pixel_to_ray`, computed once per grid and heading.
    """
    ray = geometry.pano_pixel_to_ray(*depth_grid(h, w, pano_wh), pano_wh[0], pano_wh[1], yaw_deg)
    east, north = ray[..., 0].astype(np.float32), ray[..., 1].astype(np.float32)
    return east, north, np.hypot(east, north)


DISTANCES = ("horizontal", "3d")


def correspondence_field(range_m: np.ndarray, pano_wh: tuple[int, int], cam_xy: tuple[float, float],
                         gsd: float, sat_size: int, max_distance_m: float, yaw_deg: float = 0.0,
                         distance: str = "horizontal"):
    """(sat_x, sat_y, distance, valid) on the depth grid; NaN ranges are invalid.

    ``distance`` of a point from the camera centre for the valid-area cut: ``horizontal`` (on the
    satellite image's plane, the default) or ``3d`` (along the ray). Equal to
    :func:`geometry.pano_to_sat` on the depth grid (float32 arithmetic).
    """
    if distance not in DISTANCES:
        raise UserError(f"valid_distance={distance!r}: expected one of {', '.join(DISTANCES)}")
    east, north, horizontal = ray_table(*range_m.shape, tuple(pano_wh), float(yaw_deg))
    metres_per_px = np.float32(1.0 / gsd)
    sx = range_m * east * metres_per_px + np.float32(cam_xy[0])
    sy = np.float32(cam_xy[1]) - range_m * north * metres_per_px
    dist = range_m * horizontal if distance == "horizontal" else range_m
    with np.errstate(invalid="ignore"):  # NaN ranges compare False: invalid
        valid = (dist <= max_distance_m) & (sx >= 0) & (sx < sat_size) & (sy >= 0) & (sy < sat_size)
    return sx, sy, dist, valid


def field_arrays(sx: np.ndarray, sy: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of a field's ``cvfm.npz`` member, in their stored order (decipixels, 0 where invalid)."""
    planes = {f"sat_{axis}_dpx": np.rint(np.where(valid, v, 0) * DECI).astype(np.int16)
              for axis, v in (("x", sx), ("y", sy))}
    return {**planes, "valid": valid.astype(np.uint8)}


def decode_field(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """(sat_xy float32 (h, w, 2), valid bool (h, w)) from the decoded npz members."""
    xy = np.stack([arrays["sat_x_dpx"], arrays["sat_y_dpx"]], -1).astype(np.float32) / DECI
    return xy, arrays["valid"].astype(bool)


def field_stats(dist: np.ndarray, valid: np.ndarray) -> dict:
    """Valid share and the histogram of horizontal distances (5 m bins up to 30 m) of valid pixels."""
    d = dist[valid]
    d = d[d <= HIST_EDGES_M[-1]]
    bins = np.minimum(d // HIST_BIN_M, len(HIST_EDGES_M) - 2).astype(np.int64)  # last bin closed, as np.histogram
    hist = np.bincount(bins, minlength=len(HIST_EDGES_M) - 1)
    return {"valid_fraction": float(valid.mean()), "valid_pixels": int(valid.sum()),
            "distance_hist": [int(v) for v in hist], "distance_hist_edges_m": list(HIST_EDGES_M)}
