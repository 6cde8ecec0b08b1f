"""The read side of shard members: their bytes -> values. Nothing is ever unpickled.

Each decoder takes ``(ext, data, rgb)``: ``ext`` names the member in errors, ``rgb`` only matters to
images (OpenCV's BGR order otherwise).
"""

from __future__ import annotations

import functools
import io
import json
import math
import zipfile

import cv2
import numpy as np
import simplejpeg

from pipeline.storage.members.headers import jpeg_size, png_size
from viewbridge.errors import UserError

cv2.setNumThreads(1)  # one decode per loader process; parallelism comes from the workers


class MemberError(UserError):
    """A member that does not decode as its extension says; the message names the member."""


def last_extension(ext: str) -> str:
    """``jpg`` for ``pano.jpg``: what picks a member's format."""
    return ext.rsplit(".", 1)[-1]


def decode_json(ext: str, data: bytes, rgb: bool = False) -> dict:
    try:
        return json.loads(data)
    except RecursionError:
        raise MemberError(f"member .{ext} is JSON nested too deeply") from None
    except ValueError as err:
        raise MemberError(f"member .{ext} is not valid JSON ({str(err)[:120]})") from None


def decode_image(ext: str, data: bytes, rgb: bool = False) -> np.ndarray:
    """uint8 HWC, BGR or (``rgb``) RGB; greyscale is expanded to three channels."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB if rgb else cv2.IMREAD_COLOR)
    if image is None:
        raise MemberError(f"member .{ext} does not decode as an image")
    return image


def decode_npy(ext: str, data: bytes, rgb: bool = False) -> np.ndarray:
    """A read-only array over the bytes of a .npy file, without copying (object arrays refused)."""
    shape, fortran, dtype, offset = _npy_header(data[:_npy_header_end(data)])
    if dtype.hasobject:
        raise MemberError(f"member .{ext} holds Python objects (a pickle); refused")
    count = math.prod(shape)  # 1 for a 0-d array
    array = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return array.reshape(shape, order="F" if fortran else "C")


def _npy_header_end(data: bytes) -> int:
    """Where a .npy file's array data starts: magic (6), version (2), header length (2 bytes in
    version 1, else 4) and the header. A malformed file fails in :func:`_npy_header`."""
    if data[6:7] == b"\x01":
        return 10 + int.from_bytes(data[8:10], "little")
    return 12 + int.from_bytes(data[8:12], "little")


@functools.lru_cache(maxsize=256)
def _npy_header(prefix: bytes) -> tuple[tuple, bool, np.dtype, int]:
    """(shape, Fortran order, dtype, data offset) parsed by numpy. The members of one field share
    their header bytes, so the parse (numpy evaluates the header's dict literal) is done once per
    field instead of per sample (BENCHMARKS.md, "Member decode")."""
    f = io.BytesIO(prefix)
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
        np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    return shape, fortran, dtype, f.tell()


MAX_ARRAY_BYTES = 256 << 20  # one array of an .npz: far above any stage's (a CVFM field plane at DReSS-D's size: 4 MB)


def decode_npz(ext: str, data: bytes, rgb: bool = False) -> dict[str, np.ndarray]:
    return read_npz(data, f"member .{ext}")


def read_npz(data: bytes, what: str, max_array_bytes: int = MAX_ARRAY_BYTES) -> dict[str, np.ndarray]:
    """The arrays of an .npz, each sized from its header before a byte of it is allocated: an array
    larger than ``max_array_bytes``, one whose header and zip entry disagree on its size (a small
    file that declares a huge array), object arrays and entries that are not .npy are refused."""
    arrays = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    raise MemberError(f"{what}: entry {info.filename!r} is not a .npy array")
                with z.open(info) as f:
                    arrays[info.filename[: -len(".npy")]] = _bounded_npy(f, info, what, max_array_bytes)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as err:
        raise MemberError(f"{what}: not a readable .npz ({err})") from None
    return arrays


def _bounded_npy(f, info: zipfile.ZipInfo, what: str, max_bytes: int) -> np.ndarray:
    try:
        version = np.lib.format.read_magic(f)
        shape, fortran, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                 else np.lib.format.read_array_header_2_0)(f)
    except ValueError as err:
        raise MemberError(f"{what}: {info.filename} has no valid .npy header ({err})") from None
    if dtype.hasobject:
        raise MemberError(f"{what}: {info.filename} holds Python objects (a pickle); refused")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > max_bytes:
        raise MemberError(f"{what}: {info.filename} declares {shape} {dtype} ({nbytes} bytes), more than the "
                          f"{max_bytes} bytes an array may have; refused before allocating it")
    if info.file_size != f.tell() + nbytes:
        raise MemberError(f"{what}: {info.filename} declares {shape} {dtype} ({nbytes} bytes) but its zip entry "
                          f"holds {info.file_size - f.tell()}")
    body = f.read(nbytes)
    if len(body) != nbytes:
        raise MemberError(f"{what}: {info.filename} ends after {len(body)} of its {nbytes} bytes")
    return np.frombuffer(body, dtype=dtype).reshape(shape, order="F" if fortran else "C")


def image_shape(ext: str, data: bytes) -> tuple[int, int, int]:
    """(height, width, 3) of a jpg/png member from its header alone (what an RGB decode yields)."""
    last = last_extension(ext)
    hw = jpeg_size(data) if last in ("jpg", "jpeg") else png_size(data) if last == "png" else None
    if hw is None:
        raise MemberError(f"member .{ext} has no readable image header")
    return *hw, 3


def decode_image_into(ext: str, data: bytes, out: np.ndarray) -> np.ndarray:
    """Decode a jpg/png member as RGB into ``out`` (H, W, 3 uint8, the shape its header gives).

    JPEGs are decoded by libjpeg-turbo straight into ``out`` (simplejpeg; the same pixels as
    OpenCV's decoder, without an allocation and a copy per image); PNGs through OpenCV.
    """
    shape = image_shape(ext, data)
    if shape != out.shape:
        raise MemberError(f"member .{ext} is {shape[1]} x {shape[0]}, expected {out.shape[1]} x {out.shape[0]} "
                          "like the rest of its batch")
    if last_extension(ext) in ("jpg", "jpeg"):
        try:
            simplejpeg.decode_jpeg(data, "RGB", buffer=out)
        except ValueError as e:
            raise MemberError(f"member .{ext} does not decode as a JPEG ({e})") from None
    else:
        out[...] = decode_image(ext, data, rgb=True)
    return out
