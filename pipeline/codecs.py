"""Decoding tar members by extension. Nothing is ever unpickled."""

from __future__ import annotations

import io
import json
import struct

import cv2
import numpy as np
import simplejpeg

from viewbridge.errors import UserError

cv2.setNumThreads(1)  # one decode per loader process; parallelism comes from the workers


class MemberError(UserError):
    pass


def npy_view(data: bytes) -> np.ndarray:
    """A read-only array over the bytes of a .npy file, without copying (object arrays refused)."""
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
        np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    if dtype.hasobject:
        raise MemberError("member .npy holds Python objects (a pickle); refused")
    count = int(np.prod(shape)) if shape else 1
    array = np.frombuffer(data, dtype=dtype, count=count, offset=f.tell())
    return array.reshape(shape, order="F" if fortran else "C")


def decode_member(ext: str, data: bytes, rgb: bool = False):
    """JSON -> dict, jpg/png -> uint8 HWC array (BGR, or RGB with ``rgb``), npy -> array,
    npz -> dict of arrays."""
    last = ext.rsplit(".", 1)[-1]
    if last == "json":
        return json.loads(data)
    if last in ("jpg", "jpeg", "png"):
        flag = cv2.IMREAD_COLOR_RGB if rgb else cv2.IMREAD_COLOR
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if image is None:
            raise MemberError(f"member .{ext} does not decode as an image")
        return image
    if last == "npy":
        return npy_view(data)
    if last == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if last in ("pickle", "pkl", "pyd", "pth"):
        raise MemberError(f"member .{ext} is a pickle; pickled members are refused")
    raise MemberError(f"member .{ext} has an unknown extension")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_shape(ext: str, data: bytes) -> tuple[int, int, int]:
    """(height, width, 3) of a jpg/png member from its header alone (what an RGB decode yields)."""
    last = ext.rsplit(".", 1)[-1]
    try:
        if last in ("jpg", "jpeg"):
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            return height, width, 3
        if last == "png" and data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR":
            width, height = struct.unpack(">II", data[16:24])
            return height, width, 3
    except ValueError as e:
        raise MemberError(f"member .{ext} has no readable image header ({e})") from None
    raise MemberError(f"member .{ext} has no readable image header")


def decode_image_into(ext: str, data: bytes, out: np.ndarray) -> np.ndarray:
    """Decode a jpg/png member as RGB into ``out`` (H, W, 3 uint8, the shape its header gives).

    JPEGs are decoded by libjpeg-turbo straight into ``out`` (simplejpeg; the same pixels as
    OpenCV's decoder, without an allocation and a copy per image); PNGs through OpenCV.
    """
    shape = image_shape(ext, data)
    if shape != out.shape:
        raise MemberError(f"member .{ext} is {shape[1]} x {shape[0]}, expected {out.shape[1]} x {out.shape[0]} "
                          "like the rest of its batch")
    if ext.rsplit(".", 1)[-1] in ("jpg", "jpeg"):
        try:
            simplejpeg.decode_jpeg(data, "RGB", buffer=out)
        except ValueError as e:
            raise MemberError(f"member .{ext} does not decode as a JPEG ({e})") from None
    else:
        out[...] = decode_member(ext, data, rgb=True)
    return out
