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

from pipeline.records import BadInput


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


def decode_depth(data: bytes, name: str, spec: DepthSpec, expected_hw: tuple[int, int]) -> np.ndarray:
    """Range in metres (float32) with NaN where there is no hit; raises BadInput."""
    from pipeline.source_images import decode

    if spec.name == "npy_m":
        from pipeline.members import MemberError, decode_npy

        try:  # the header read first: a file that declares more than it holds is refused unallocated
            raw = decode_npy("npy", data).astype(np.float32)
        except (MemberError, ValueError) as err:
            raise BadInput("decode_error", f"{name}: not a .npy depth map ({err})") from None
    else:
        raw = decode(data, name, tuple(expected_hw), flags=cv2.IMREAD_UNCHANGED)
        if raw.ndim == 3:
            raw = raw[..., spec.channel or 0]
    if raw.shape[:2] != tuple(expected_hw):
        raise BadInput("bad_size", f"{name}: depth map is {raw.shape[1]} x {raw.shape[0]} px, expected "
                                   f"{expected_hw[1]} x {expected_hw[0]} (1/4 of the panorama)")
    depth = _uint8_table(spec)[raw] if raw.dtype == np.uint8 else to_metres(raw.astype(np.float32), spec)
    if not np.isfinite(depth).any():
        raise BadInput("bad_depth", f"{name}: every depth value is invalid (no hit)")
    return depth


def to_metres(raw: np.ndarray, spec: DepthSpec) -> np.ndarray:
    """Stored values -> metres (float32), NaN where the spec says "no hit"."""
    invalid = ~np.isfinite(raw)
    if spec.invalid_at_or_above is not None:
        invalid |= raw >= spec.invalid_at_or_above
    if spec.invalid_at_or_below is not None:
        invalid |= raw <= spec.invalid_at_or_below
    return np.where(invalid, np.nan, raw * spec.scale_m).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _uint8_table(spec: DepthSpec) -> np.ndarray:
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
