"""Exact renderers of a :class:`~pipeline.synth.city.City`: panoramas and orthophotos.

Panoramas are ray-cast column by column: every box is an extruded footprint from the ground to
its height, so along one azimuth the first surface hit at elevation ``el`` is the nearest box
whose facade spans ``el``, else the ground plane, else the sky. Ranges are exact (no marching).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.city import City
from viewbridge import geometry

MAX_RANGE_M = 200.0
FLOOR_M, BAY_M = 3.2, 3.0
SKY_TOP, SKY_HORIZON = np.float32([225, 170, 110]), np.float32([245, 225, 205])


@dataclass
class PanoramaRender:
    """BGR image, range along each pixel's ray in metres (inf for sky), hit heights (m)."""

    image: np.ndarray
    range_m: np.ndarray
    hit_up_m: np.ndarray


def _column_box_hits(city: City, cam_e: float, cam_n: float, de: np.ndarray, dn: np.ndarray):
    """Horizontal entry distance (W, K) of each column's ray into each nearby box, and its face."""
    b = city.boxes
    near = ((np.maximum(b[:, 0] - cam_e, 0) ** 2 + np.maximum(cam_e - b[:, 1], 0) ** 2
             + np.maximum(b[:, 2] - cam_n, 0) ** 2 + np.maximum(cam_n - b[:, 3], 0) ** 2)
            < MAX_RANGE_M**2)
    idx = np.flatnonzero(near)
    b = b[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_e = 1.0 / de[:, None]
        inv_n = 1.0 / dn[:, None]
        te0, te1 = (b[None, :, 0] - cam_e) * inv_e, (b[None, :, 1] - cam_e) * inv_e
        tn0, tn1 = (b[None, :, 2] - cam_n) * inv_n, (b[None, :, 3] - cam_n) * inv_n
    te_near, te_far = np.fmin(te0, te1), np.fmax(te0, te1)
    tn_near, tn_far = np.fmin(tn0, tn1), np.fmax(tn0, tn1)
    # A ray parallel to a slab is inside it for all t or never.
    inside_e = (cam_e > b[None, :, 0]) & (cam_e < b[None, :, 1])
    inside_n = (cam_n > b[None, :, 2]) & (cam_n < b[None, :, 3])
    te_near = np.where(np.isnan(te_near), np.where(inside_e, -np.inf, np.inf), te_near)
    te_far = np.where(np.isnan(te_far), np.where(inside_e, np.inf, -np.inf), te_far)
    tn_near = np.where(np.isnan(tn_near), np.where(inside_n, -np.inf, np.inf), tn_near)
    tn_far = np.where(np.isnan(tn_far), np.where(inside_n, np.inf, -np.inf), tn_far)
    t_enter = np.maximum(te_near, tn_near)
    t_exit = np.minimum(te_far, tn_far)
    hit = (t_enter <= t_exit) & (t_enter > 0)
    t = np.where(hit, t_enter, np.inf)
    east_face = te_near >= tn_near  # entered through an east or west wall
    return t, east_face, idx


def render_panorama(city: City, cam_e: float, cam_n: float, cam_h: float, width: int,
                    height: int) -> PanoramaRender:
    """North-aligned equirectangular panorama from a camera ``cam_h`` m above the ground."""
    az, _ = geometry.pano_pixel_to_angles(np.arange(width) + 0.5, 0, width, height)
    _, el = geometry.pano_pixel_to_angles(0, np.arange(height) + 0.5, width, height)
    de, dn = np.sin(np.radians(az)), np.cos(np.radians(az))
    t, east_face, idx = _column_box_hits(city, cam_e, cam_n, de, dn)
    order = np.argsort(t, axis=1)
    t = np.take_along_axis(t, order, 1)
    face = np.take_along_axis(east_face, order, 1)
    box = idx[order]
    k = t.shape[1]
    top = np.where(np.isfinite(t), np.degrees(np.arctan2(city.boxes[box, 4] - cam_h, t)), -100.0)
    cummax = np.maximum.accumulate(top, axis=1)
    # One global searchsorted: column j's values live in [1000 j - 100, 1000 j + 90].
    offsets = 1000.0 * np.arange(width)[:, None]
    first = np.searchsorted((cummax + offsets).ravel(), (el[None, :] + offsets).ravel())
    first = first.reshape(width, height) - k * np.arange(width)[:, None]
    has_box = first < k
    safe = np.minimum(first, max(k - 1, 0))
    cols = np.arange(width)[:, None]
    t_hit = np.where(has_box, t[cols, safe] if k else np.inf, np.inf)
    el_rad = np.radians(el)[None, :]
    bottom = np.degrees(np.arctan2(-cam_h, t_hit))
    facade = has_box & (el[None, :] >= bottom)
    ground = ~facade & (el[None, :] < 0)
    with np.errstate(divide="ignore"):
        r_ground = cam_h / np.tan(-el_rad)
    ground &= r_ground < 1e6
    horizontal = np.where(facade, t_hit, np.where(ground, r_ground, np.inf))
    up = np.where(facade, cam_h + horizontal * np.tan(el_rad), np.where(ground, 0.0, np.nan))
    with np.errstate(invalid="ignore"):
        rng_m = np.where(facade | ground, horizontal / np.cos(el_rad), np.inf)
    hit_e = cam_e + np.where(np.isfinite(horizontal), horizontal, 0) * de[:, None]
    hit_n = cam_n + np.where(np.isfinite(horizontal), horizontal, 0) * dn[:, None]

    image = np.empty((width, height, 3), np.float32)
    sky_w = np.clip(el / 90.0, 0, 1)[None, :, None]
    image[:] = SKY_HORIZON * (1 - sky_w) + SKY_TOP * sky_w
    image[ground] = city.sample(city.ground, hit_e[ground], hit_n[ground])
    if facade.any():
        fb = box[cols, safe][facade]
        ff = face[cols, safe][facade]
        along = np.where(ff, hit_n[facade], hit_e[facade])
        z = up[facade]
        colour = city.facade_bgr[fb] * np.where(ff, 0.85, 1.0)[:, None]
        building = city.kinds[fb] == 0
        window = (building & (np.mod(z, FLOOR_M) > 1.0) & (np.mod(z, FLOOR_M) < 2.4)
                  & (np.mod(along, BAY_M) > 0.7) & (np.mod(along, BAY_M) < 2.3))
        colour[window] = colour[window] * 0.35 + np.float32([90, 60, 40])
        leafy = ~building
        colour[leafy] *= (0.8 + 0.4 * (np.mod(np.floor(z * 3) + np.floor(along * 3), 2)))[leafy, None]
        image[facade] = colour
    return PanoramaRender(
        np.clip(image, 0, 255).astype(np.uint8).transpose(1, 0, 2),
        rng_m.astype(np.float32).T,
        up.astype(np.float32).T,
    )


def render_ortho(city: City, east: np.ndarray, north: np.ndarray) -> np.ndarray:
    """True orthophoto (BGR uint8) sampled at world points (H, W) arrays of east and north."""
    return city.sample(city.ortho, east, north)
