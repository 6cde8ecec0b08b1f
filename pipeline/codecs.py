"""Decoding tar members by extension. Nothing is ever unpickled."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np


class MemberError(ValueError):
    pass


def decode_member(ext: str, data: bytes):
    """JSON -> dict, jpg/png -> BGR uint8 array, npy -> array, npz -> dict of arrays."""
    last = ext.rsplit(".", 1)[-1]
    if last == "json":
        return json.loads(data)
    if last in ("jpg", "jpeg", "png"):
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise MemberError(f"member .{ext} does not decode as an image")
        return image
    if last == "npy":
        return np.load(io.BytesIO(data), allow_pickle=False)
    if last == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if last in ("pickle", "pkl", "pyd", "pth"):
        raise MemberError(f"member .{ext} is a pickle; pickled members are refused")
    raise MemberError(f"member .{ext} has an unknown extension")
