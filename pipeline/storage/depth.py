"""Depth map encodings as small specs: how stored values become metres along the ray.

DReSS-D (docs/source-formats.md): 8-bit JPEG, channel 0, metres = value * 0.2, 255 = no hit (sky);
JPEG ringing makes values near 255 noisy, so values >= 250 are treated as invalid, and the map
is read at its own resolution (nearest-neighbour: no interpolation across depth edges).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthSpec:
    name: str
    scale_m: float  # metres per stored unit
    invalid_at_or_above: float | None  # stored values >= this are "no hit"
    invalid_at_or_below: float | None  # stored values <= this are "no hit"
    channel: int | None  # colour channel to read (None: single-channel file)
    kind: str = "range"  # range: distance along the ray | planar: not supported


PRESETS = {
    "dressd": DepthSpec("dressd", 0.2, 250, None, 0),
    "png16_mm": DepthSpec("png16_mm", 0.001, None, 0, None),
    "npy_m": DepthSpec("npy_m", 1.0, None, 0, None),
}


def to_metres(raw: np.ndarray, spec: DepthSpec) -> np.ndarray:
    """Stored values -> metres (float32), NaN where the spec says "no hit"."""
    invalid = ~np.isfinite(raw)
    if spec.invalid_at_or_above is not None:
        invalid |= raw >= spec.invalid_at_or_above
    if spec.invalid_at_or_below is not None:
        invalid |= raw <= spec.invalid_at_or_below
    return np.where(invalid, np.nan, raw * spec.scale_m).astype(np.float32)


@functools.lru_cache(maxsize=8)
def uint8_table(spec: DepthSpec) -> np.ndarray:
    """:func:`to_metres` of every 8-bit value: decoding an 8-bit map is one table lookup."""
    return to_metres(np.arange(256, dtype=np.float32), spec)


def encode_dressd(range_m: np.ndarray, quality: int = 95) -> bytes:
    """Encode ranges the way DReSS-D does (for synthetic worlds): value = round(m / 0.2), 255 = none."""
    spec = PRESETS["dressd"]
    finite = np.isfinite(range_m)
    units = np.round(np.where(finite, range_m, 0.0) / spec.scale_m)
    values = np.where(finite & (units <= 254), units, 255).clip(0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", np.repeat(values[..., None], 3, axis=2),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes()
