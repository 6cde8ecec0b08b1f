"""Decoding tar members by extension. Nothing is ever unpickled."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np

cv2.setNumThreads(1)  # one decode per loader process; parallelism comes from the workers


class MemberError(ValueError):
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
