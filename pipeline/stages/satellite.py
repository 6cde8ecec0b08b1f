"""The GSD-scaled satellite crop: a tile resampled to a target GSD and extent about its centre
(or about a point shifted from it, DReSS-D's localization protocol)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewbridge import geometry


@dataclass
class CropGeometry:
    scale: float  # crop px per tile px
    offset_x: float  # crop coordinates of the tile's left and top edges
    offset_y: float
    cam_x: float  # camera position in the crop (docs/data-format.md coordinates)
    cam_y: float
    gsd: float
    size: int  # crop side (px)
    valid_box: tuple[float, float, float, float]  # x0, y0, x1, y1 of the area covered by the tile


@dataclass
class SatelliteCrop:
    image: np.ndarray
    geometry: CropGeometry


def crop_geometry(tile_px: int, tile_gsd: float, cam_xy: tuple[float, float], size: int,
                  gsd: float, shift_px: tuple[float, float] = (0.0, 0.0)) -> CropGeometry:
    """Where a square north-up tile of ``tile_px`` px lands in a ``size`` px crop at ``gsd`` m/px,
    its content moved by ``shift_px`` tile pixels from the centred crop."""
    scale, ox, oy = geometry.shifted_crop_transform(tile_px, tile_gsd, size, gsd, shift_px)
    x0, y0 = max(ox, 0.0), max(oy, 0.0)
    x1, y1 = min(scale * tile_px + ox, float(size)), min(scale * tile_px + oy, float(size))
    return CropGeometry(scale, ox, oy, scale * cam_xy[0] + ox, scale * cam_xy[1] + oy, gsd, size,
                        (x0, y0, x1, y1))


def warp_crop(tile: np.ndarray, geo: CropGeometry) -> np.ndarray:
    """Resample ``tile`` into the crop ``geo`` describes (bilinear); black beyond the tile."""
    # OpenCV addresses pixel centres at integer coordinates: x_cv = x - 0.5 on both sides.
    sx, sy = geo.offset_x + 0.5 * geo.scale - 0.5, geo.offset_y + 0.5 * geo.scale - 0.5
    matrix = np.float32([[geo.scale, 0, sx], [0, geo.scale, sy]])
    return cv2.warpAffine(tile, matrix, (geo.size, geo.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def gsd_crop(tile: np.ndarray, tile_gsd: float, cam_xy: tuple[float, float], size: int,
             gsd: float) -> SatelliteCrop:
    """Resample ``tile`` (square, north-up) to ``size`` px at ``gsd`` m/px about its centre.

    Where the crop reaches beyond the tile it is padded with black and ``valid_box`` says where
    the tile's pixels are.
    """
    geo = crop_geometry(tile.shape[1], tile_gsd, cam_xy, size, gsd)
    return SatelliteCrop(warp_crop(tile, geo), geo)
