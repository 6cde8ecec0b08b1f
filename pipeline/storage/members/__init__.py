"""Shard members: one table from a member's extension to how it is read and written.

A member's name is ``<field>.<ext>`` (``pano.jpg``, ``grd_dino.npy``, ``cvfm.npz``); its last
extension picks the format. The read side is :mod:`pipeline.storage.members.read`, the write side
:mod:`pipeline.storage.members.write`, image headers :mod:`pipeline.storage.members.headers`. A new member format
is one row of ``FORMATS`` (docs/architecture.md, "A shard member format").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from pipeline.storage.members import read, write
from pipeline.storage.members.read import (
    MemberError,
    decode_image_into,
    decode_npy,
    image_shape,
    last_extension,
    read_npz,
)

__all__ = ["FORMATS", "MemberError", "MemberFormat", "decode_image_into", "decode_member", "decode_npy",
           "encode_member", "image_shape", "read_npz"]


@dataclass(frozen=True)
class MemberFormat:
    """How one member format is decoded (``(ext, data, rgb)`` -> value) and encoded
    (``(value, settings)`` -> bytes)."""

    decode: Callable[[str, bytes, bool], object]
    encode: Callable[[object, Mapping], bytes]


JPEG = MemberFormat(read.decode_image, write.encode_jpeg)
FORMATS: dict[str, MemberFormat] = {
    "json": MemberFormat(read.decode_json, write.encode_json),
    "jpg": JPEG,
    "jpeg": JPEG,
    "png": MemberFormat(read.decode_image, write.encode_png),
    "npy": MemberFormat(read.decode_npy, write.encode_npy),
    "npz": MemberFormat(read.decode_npz, write.encode_npz),
}
PICKLES = ("pickle", "pkl", "pyd", "pth")  # refused by name: nothing in a shard is ever unpickled


def member_format(ext: str) -> MemberFormat:
    """The format of a member named ``<field>.<ext>`` (or of a bare extension)."""
    last = last_extension(ext)
    if last in FORMATS:
        return FORMATS[last]
    if last in PICKLES:
        raise MemberError(f"member .{ext} is a pickle; pickled members are refused")
    raise MemberError(f"member .{ext} has an unknown extension (known: {', '.join(FORMATS)})")


def decode_member(ext: str, data: bytes, rgb: bool = False):
    """JSON -> dict, jpg/png -> uint8 HWC array (BGR, or RGB with ``rgb``), npy -> array (read-only,
    over ``data``), npz -> dict of arrays."""
    return member_format(ext).decode(ext, data, rgb)


def encode_member(ext: str, value, settings: Mapping = write.NO_SETTINGS) -> bytes:
    """The bytes of member ``ext`` holding ``value``; ``settings``: the config section that stores it."""
    return member_format(ext).encode(value, settings)
