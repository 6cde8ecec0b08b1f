"""The dataset's own image files (panoramas, satellite tiles, depth maps) -> arrays. Bad input is
turned into :class:`BadInput` (never silent). Stored members are written by pipeline/storage/members/.

OpenCV returns an image for a truncated JPEG (the missing part grey) and only prints a warning;
so truncation is detected from the bytes: a JPEG must end with the EOI marker and a PNG with
its IEND chunk.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.storage.depth import DepthSpec, to_metres, uint8_table
from pipeline.storage.members import MemberError, decode_npy
from pipeline.storage.members.headers import JPEG_EOI, JPEG_SOI, PNG_IEND, PNG_SIGNATURE, image_size
from pipeline.storage.records import BadInput

REDUCED_FLAGS = (cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_REDUCED_COLOR_8)
cv2.setNumThreads(1)  # one decode per worker process; parallelism comes from Dask


def check_complete(data: bytes, name: str) -> None:
    """Raise BadInput unless ``data`` is a complete JPEG or PNG file."""
    if not data:
        raise BadInput("empty_file", f"{name}: file is empty (0 bytes)")
    if data.startswith(JPEG_SOI):
        if not data.rstrip(b"\x00").endswith(JPEG_EOI):
            raise BadInput("truncated_file", f"{name}: JPEG has no end-of-image marker "
                                             f"(truncated at {len(data)} bytes)")
    elif data.startswith(PNG_SIGNATURE):
        if not data.endswith(PNG_IEND):
            raise BadInput("truncated_file", f"{name}: PNG has no IEND chunk "
                                             f"(truncated at {len(data)} bytes)")
    else:
        raise BadInput("decode_error", f"{name}: not a JPEG or PNG file "
                                       f"(starts with {data[:8]!r})")


MAX_PIXELS = 1 << 26  # 64 Mpx: an image without an expected size may declare at most this many


def decode(data: bytes, name: str, expected_hw: tuple[int, int] | None = None,
           reduce: int = 1, flags: int | None = None) -> np.ndarray:
    """BGR uint8 image; ``reduce`` in (1, 2, 4, 8) decodes a JPEG at reduced DCT scale.

    The size is read from the header before any pixel is decoded: a header that declares another
    size than ``expected_hw`` (or more than MAX_PIXELS without one) is ``bad_size``, so a lying or
    enormous header costs neither the decoder's memory nor a failed job.
    """
    header_size(data, name, expected_hw)
    if flags is None:
        flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}[reduce if data.startswith(JPEG_SOI) else 1]
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as err:
        detail = str(err).strip()[:120]
        raise BadInput("decode_error", f"{name}: OpenCV could not decode the image ({detail})") from None
    if image is None:
        raise BadInput("decode_error", f"{name}: OpenCV could not decode the image")
    if expected_hw is not None:
        got = image.shape[:2]
        want = tuple(-(-d // reduce) for d in expected_hw) if flags in REDUCED_FLAGS else tuple(expected_hw)
        if tuple(got) != want:
            raise BadInput("bad_size", f"{name}: image is {got[1]} x {got[0]} px, "
                                       f"expected {expected_hw[1]} x {expected_hw[0]}")
    return image


def header_size(data: bytes, name: str, expected_hw: tuple[int, int] | None) -> tuple[int, int]:
    """(height, width) of a complete JPEG or PNG read from its header, without decoding the pixels;
    raises BadInput for incomplete files, unreadable headers and sizes other than ``expected_hw``
    (without one, more than MAX_PIXELS)."""
    check_complete(data, name)
    hw = image_size(data)
    if hw is None:
        raise BadInput("decode_error", f"{name}: no image size in the file header")
    if expected_hw is None and hw[0] * hw[1] > MAX_PIXELS:
        raise BadInput("bad_size", f"{name}: header declares {hw[1]} x {hw[0]} px, more than the "
                                   f"{MAX_PIXELS} pixels allowed")
    if expected_hw is not None and hw != tuple(expected_hw):
        raise BadInput("bad_size", f"{name}: image is {hw[1]} x {hw[0]} px, "
                                   f"expected {expected_hw[1]} x {expected_hw[0]}")
    return hw


def jpeg_scale_for(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> int:
    """Largest DCT reduction (1, 2, 4, 8) that still decodes at least the target size."""
    for r in (8, 4, 2):
        if src_hw[0] // r >= dst_hw[0] and src_hw[1] // r >= dst_hw[1]:
            return r
    return 1


def decode_depth(data: bytes, name: str, spec: DepthSpec, expected_hw: tuple[int, int]) -> np.ndarray:
    """Range in metres (float32) with NaN where there is no hit; raises BadInput."""
    if spec.name == "npy_m":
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
    depth = uint8_table(spec)[raw] if raw.dtype == np.uint8 else to_metres(raw.astype(np.float32), spec)
    if not np.isfinite(depth).any():
        raise BadInput("bad_depth", f"{name}: every depth value is invalid (no hit)")
    return depth
