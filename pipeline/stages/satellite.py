"""The GSD-scaled satellite crop: a tile resampled to a target GSD and extent about its centre."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewbridge import geometry


@dataclass
class SatelliteCrop:
    image: np.ndarray
    cam_x: float  # camera position in the crop (DATA_CONTRACT.md coordinates)
    cam_y: float
    gsd: float
    valid_box: tuple[float, float, float, float]  # x0, y0, x1, y1 of the area covered by the tile


def gsd_crop(tile: np.ndarray, tile_gsd: float, cam_xy: tuple[float, float], size: int,
             gsd: float) -> SatelliteCrop:
    """Resample ``tile`` (square, north-up) to ``size`` px at ``gsd`` m/px about its centre.

    Where the crop reaches beyond the tile it is padded with black and ``valid_box`` says where
    the tile's pixels are.
    """
    src = tile.shape[1]
    scale, offset = geometry.centred_crop_transform(src, tile_gsd, size, gsd)
    # OpenCV addresses pixel centres at integer coordinates: x_cv = x - 0.5 on both sides.
    shift = offset + 0.5 * scale - 0.5
    matrix = np.float32([[scale, 0, shift], [0, scale, shift]])
    image = cv2.warpAffine(tile, matrix, (size, size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT)
    lo, hi = max(offset, 0.0), min(scale * src + offset, float(size))
    return SatelliteCrop(image, scale * cam_xy[0] + offset, scale * cam_xy[1] + offset, gsd,
                         (lo, lo, hi, hi))
