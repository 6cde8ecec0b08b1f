"""Pseudo-height maps from a satellite depth prior (ViewBridge Sec. 3.2).

Depth Anything V2 (relative) predicts affine-invariant inverse depth: larger is nearer the
(overhead) camera, i.e. higher. The ground is the farthest surface, so the smallest value is
anchored at ``anchor_m`` (default -3 m: the ground 3 m below the ground-view camera) and the rest
is scaled linearly:
- ``scale_rule: range``: the largest value maps to ``top_m`` (default 10 m, the top of the BEV
  height layers), so heights span [anchor_m, top_m];
- ``scale_rule: per_unit``: ``metres_per_unit`` metres per unit of inverse depth above the minimum.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from pipeline.stages.features import to_model_input
from viewbridge import geometry
from viewbridge.errors import UserError


def model_input_size(hw: tuple[int, int], shorter: int = 518, multiple: int = 14) -> tuple[int, int]:
    """Depth Anything's input: shorter side ``shorter``, aspect kept, both sides multiples of 14."""
    h, w = hw
    s = shorter / min(h, w)
    return (int(round(h * s / multiple)) * multiple, int(round(w * s / multiple)) * multiple)


@torch.inference_mode()
def inverse_depth(model, images_bgr: list[np.ndarray], device: str, dtype: str,
                  shorter: int = 518) -> np.ndarray:
    """(B, H, W) relative inverse depth at each image's own size."""
    size = model_input_size(images_bgr[0].shape[:2], shorter)
    pixels = to_model_input(images_bgr, size, "imagenet", cv2.INTER_CUBIC)
    pred = model(pixel_values=pixels.to(device=device, dtype=getattr(torch, dtype))).predicted_depth
    pred = pred.float().cpu().numpy()
    h, w = images_bgr[0].shape[:2]
    return np.stack([cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) for p in pred])


def inverse_depth_to_height(inv: np.ndarray, anchor_m: float = -3.0, scale_rule: str = "range",
                            top_m: float = 10.0, metres_per_unit: float = 1.0,
                            valid: np.ndarray | None = None) -> np.ndarray:
    """Heights (m, camera frame) from inverse depth: minimum -> anchor, linear above it.

    ``valid`` (bool, same shape): the pixels that show the tile. Only they set the minimum and the
    range (black padding must not become the ground or the top); the others are set to the anchor.
    """
    inside = inv if valid is None else inv[valid]
    if inside.size == 0:
        return np.full(inv.shape, anchor_m, np.float32)
    lo = float(np.min(inside))
    if scale_rule == "range":
        span = float(np.max(inside)) - lo
        scale = (top_m - anchor_m) / span if span > 0 else 0.0
    elif scale_rule == "per_unit":
        scale = metres_per_unit
    else:
        raise UserError(f"scale_rule={scale_rule!r}: expected 'range' or 'per_unit'")
    h = anchor_m + (inv - lo) * scale
    return (h if valid is None else np.where(valid, h, anchor_m)).astype(np.float32)


def valid_mask(size: int, crop_size: int, box: tuple[float, float, float, float]) -> np.ndarray:
    """(size, size) bool: height-map pixels whose centre lies inside the crop's valid box
    (``sat_valid_x0, y0, x1, y1`` in crop pixels)."""
    centres = (np.arange(size) + 0.5) * crop_size / size
    x0, y0, x1, y1 = box
    return ((centres >= y0) & (centres <= y1))[:, None] & ((centres >= x0) & (centres <= x1))[None, :]


def layer_index(height_m: np.ndarray, layers: int = 11, z_min: float = -10.0,
                z_max: float = 10.0) -> np.ndarray:
    """Index of the nearest BEV height layer (layers evenly spaced over [z_min, z_max])."""
    step = (z_max - z_min) / (layers - 1)
    return np.clip(np.round((height_m - z_min) / step), 0, layers - 1).astype(np.uint8)


def sample_at_bev(height_map: np.ndarray, crop_size: int, crop_gsd: float, bev_n: int,
                  bev_extent_m: float) -> np.ndarray:
    """The height map sampled at the BEV cell centres (bev_n, bev_n) about the crop centre."""
    grid = geometry.bev_grid(bev_n, bev_extent_m)
    scale = height_map.shape[0] / crop_size
    x, y = geometry.enu_to_sat_pixel(grid[..., 0], grid[..., 1], crop_size / 2, crop_size / 2, crop_gsd)
    map_x = (x * scale - 0.5).astype(np.float32)
    map_y = (y * scale - 0.5).astype(np.float32)
    return cv2.remap(height_map.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
