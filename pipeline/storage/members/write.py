"""The write side of shard members: values -> their bytes, deterministic for the same input.

Each encoder takes ``(value, settings)``; ``settings`` is the config section that stores the member
(``pano``, ``sat``, ...), of which an encoder reads only its own keys, with defaults.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Mapping
from types import MappingProxyType

import cv2
import numpy as np

from viewbridge.errors import UserError

NO_SETTINGS: Mapping = MappingProxyType({})
PNG_STRATEGIES = {"default": cv2.IMWRITE_PNG_STRATEGY_DEFAULT, "rle": cv2.IMWRITE_PNG_STRATEGY_RLE,
                  "filtered": cv2.IMWRITE_PNG_STRATEGY_FILTERED}


def encode_json(row: dict, settings: Mapping = NO_SETTINGS) -> bytes:
    """Keys sorted, so equal rows give equal bytes."""
    return json.dumps(row, sort_keys=True).encode()


def encode_jpeg(image: np.ndarray, settings: Mapping = NO_SETTINGS) -> bytes:
    """A BGR image at ``jpeg_quality`` (95)."""
    return _imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(settings.get("jpeg_quality", 95))])


def encode_png(image: np.ndarray, settings: Mapping = NO_SETTINGS) -> bytes:
    """A BGR image at zlib level ``png_level`` (3) with strategy ``png_strategy`` (``default``; ``rle``
    is faster and, on aerial imagery, larger: BENCHMARKS.md "Stored-image encoders")."""
    strategy = settings.get("png_strategy", "default")
    if strategy not in PNG_STRATEGIES:
        raise UserError(f"sat.png_strategy={strategy!r}: expected one of {', '.join(PNG_STRATEGIES)}")
    return _imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(settings.get("png_level", 3)),
                                     cv2.IMWRITE_PNG_STRATEGY, PNG_STRATEGIES[strategy]])


def _imencode(ext: str, image: np.ndarray, params: list[int]) -> bytes:
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise RuntimeError(f"OpenCV failed to encode a {image.shape} image as {ext}")
    return buf.tobytes()


def encode_npy(array: np.ndarray, settings: Mapping = NO_SETTINGS) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(array), allow_pickle=False)
    return buf.getvalue()


def encode_npz(arrays: Mapping[str, np.ndarray], settings: Mapping = NO_SETTINGS) -> bytes:
    """An archive ``np.load`` reads, members in the given order, deflated at ``npz_deflate_level``
    (1: 4x smaller than stored, 2x faster than numpy's default level)."""
    buf = io.BytesIO()
    level = int(settings.get("npz_deflate_level", 1))
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as npz:
        for name, array in arrays.items():
            with npz.open(f"{name}.npy", "w") as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    return buf.getvalue()
