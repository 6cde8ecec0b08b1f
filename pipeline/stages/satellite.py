"""The GSD-scaled satellite crop: a tile resampled to a target GSD and extent about its centre
(or about a point shifted from it, DReSS-D's localization protocol). Beyond the tile the crop is
black (``sat.fill: pad``) or comes from the neighbouring tiles (``mosaic``)."""

from __future__ import annotations

from dataclasses import dataclass, replace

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


def warp_crop(tile: np.ndarray, geo: CropGeometry, border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    """Resample ``tile`` into the crop ``geo`` describes (bilinear); black beyond the tile."""
    # OpenCV addresses pixel centres at integer coordinates: x_cv = x - 0.5 on both sides.
    sx, sy = geo.offset_x + 0.5 * geo.scale - 0.5, geo.offset_y + 0.5 * geo.scale - 0.5
    matrix = np.float32([[geo.scale, 0, sx], [0, geo.scale, sy]])
    return cv2.warpAffine(tile, matrix, (geo.size, geo.size), flags=cv2.INTER_LINEAR, borderMode=border)


def _source_coords(geo: CropGeometry, dx: float, dy: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates, in a tile centred (dx, dy) tile px from the crop's tile, of the crop's
    column and row centres."""
    centres = np.arange(geo.size) + 0.5
    return (centres - geo.offset_x) / geo.scale - dx, (centres - geo.offset_y) / geo.scale - dy


def _tile_masks(geo: CropGeometry, tile_px: int, dx: float, dy: float) -> tuple[np.ndarray, np.ndarray]:
    """Crop pixels this tile gives with all four bilinear neighbours inside it, and those whose
    centre is inside it at all (the half-pixel rim, where the edge pixel is repeated)."""
    xs, ys = _source_coords(geo, dx, dy)
    full = ((ys >= 0.5) & (ys <= tile_px - 0.5))[:, None] & ((xs >= 0.5) & (xs <= tile_px - 0.5))[None]
    inside = ((ys >= 0) & (ys <= tile_px))[:, None] & ((xs >= 0) & (xs <= tile_px))[None]
    return full, inside


def mosaic_plan(geo: CropGeometry, tile_px: int, offsets: list[tuple[float, float]]) -> list[list[np.ndarray]]:
    """For the crop's tile and each neighbour at ``offsets`` (in that order): the crop pixels it gives
    with its whole bilinear footprint, then those on its half-pixel rim. Nearer tiles come first
    (the crop's own first), so each pixel has one owner; a tile that owns none need not be read."""
    filled = np.zeros((geo.size, geo.size), bool)
    masks = [_tile_masks(geo, tile_px, dx, dy) for dx, dy in [(0.0, 0.0), *offsets]]
    plan = [[np.zeros_like(filled), np.zeros_like(filled)] for _ in masks]
    for which in (0, 1):
        for owner, mask in zip(plan, masks, strict=True):
            owner[which] = mask[which] & ~filled
            filled |= owner[which]
    return plan


def mosaic_coverage(plan: list[list[np.ndarray]]) -> np.ndarray:
    """Crop pixels that real imagery covers under ``plan``."""
    return np.logical_or.reduce([mask for owner in plan for mask in owner])


def mosaic_owners(plan: list[list[np.ndarray]]) -> list[int]:
    """Indices (into the neighbour offsets) of the neighbours that own a pixel."""
    return [i for i, owner in enumerate(plan[1:]) if owner[0].any() or owner[1].any()]


def covered_box(covered: np.ndarray) -> tuple[float, float, float, float]:
    """The box grown from the crop's centre pixel while each new row or column is fully covered."""
    size = covered.shape[0]
    x0 = y0 = size // 2
    x1, y1 = x0 + 1, y0 + 1
    if not covered[y0, x0]:
        return 0.0, 0.0, 0.0, 0.0
    grown = True
    while grown:
        grown = False
        if x0 > 0 and covered[y0:y1, x0 - 1].all():
            x0, grown = x0 - 1, True
        if x1 < size and covered[y0:y1, x1].all():
            x1, grown = x1 + 1, True
        if y0 > 0 and covered[y0 - 1, x0:x1].all():
            y0, grown = y0 - 1, True
        if y1 < size and covered[y1, x0:x1].all():
            y1, grown = y1 + 1, True
    return float(x0), float(y0), float(x1), float(y1)


def mosaic_crop(tile: np.ndarray, geo: CropGeometry, neighbours: list[tuple[np.ndarray, float, float]],
                plan: list[list[np.ndarray]]) -> np.ndarray:
    """The crop with pixels beyond ``tile`` taken from ``neighbours`` (image, dx, dy: its centre's
    offset in tile pixels, east and south), resampled with the same transform, each pixel from its
    owner in ``plan`` (:func:`mosaic_plan`'s, one entry per tile, the crop's own first; the edge pixel
    repeated on a rim); pixels no tile covers stay black. The crop's own tile gives the same pixels as
    :func:`warp_crop` wherever its footprint is whole."""
    out = np.zeros((geo.size, geo.size) + tile.shape[2:], tile.dtype)
    tiles = [(tile, 0.0, 0.0), *neighbours]
    for (image, dx, dy), owner in zip(tiles, plan, strict=True):
        moved = replace(geo, offset_x=geo.offset_x + geo.scale * dx, offset_y=geo.offset_y + geo.scale * dy)
        for mask, border in zip(owner, (cv2.BORDER_CONSTANT, cv2.BORDER_REPLICATE), strict=True):
            if mask.any():
                where = mask[..., None] if out.ndim == 3 else mask
                np.copyto(out, warp_crop(image, moved, border), where=where)
    return out


def gsd_crop(tile: np.ndarray, tile_gsd: float, cam_xy: tuple[float, float], size: int,
             gsd: float) -> SatelliteCrop:
    """Resample ``tile`` (square, north-up) to ``size`` px at ``gsd`` m/px about its centre.

    Where the crop reaches beyond the tile it is padded with black and ``valid_box`` says where
    the tile's pixels are.
    """
    geo = crop_geometry(tile.shape[1], tile_gsd, cam_xy, size, gsd)
    return SatelliteCrop(warp_crop(tile, geo), geo)
