"""Decoding one sample: its members (images straight into the batch's buffers, int8 tokens
dequantised or passed on with their scales) and the heading augmentation."""

from __future__ import annotations

import numpy as np

from pipeline.stages.features import decode_tokens
from pipeline.storage.members import MemberError, decode_image_into, decode_member
from pipeline.stream.options import StreamConfig, StreamError, frozen_heading_change, yaw_limit
from viewbridge import geometry


def decode_sample(item: dict, members: dict[str, str], config: StreamConfig, epoch: int,
                  image_slots: dict[str, np.ndarray]) -> dict:
    """Decode the requested members (images into their slots of the batch's buffers), apply the
    yaw augmentation, attach the heading."""
    raw = item["members"]
    meta = decode_member("json", raw["json"])
    out = {"key": item["key"], "is_pad": item["is_pad"], "meta": meta}
    for f, ext in members.items():
        if f in image_slots:
            try:
                out[f] = decode_image_into(ext, raw[ext], image_slots[f])
            except MemberError as e:
                raise StreamError(f"sample {item['key']}: {e}") from None
        elif f != "meta":
            out[f] = decode_member(ext, raw[ext], rgb=True)
            scale = f"{f}.scale.npy"
            if scale in raw and config.dequantize == "device":  # int8 + scales travel; the model's device multiplies
                out[f"{f}_scale"] = decode_member(scale, raw[scale])
            elif scale in raw:
                out[f] = decode_tokens(out[f], decode_member(scale, raw[scale])).astype(np.float16)
    yaw = float(meta["yaw"])
    if yaw_limit(config.orientation) > 0:
        yaw = roll_views(out, meta, config, epoch)
    out["yaw"] = yaw
    return out


def roll_columns(key: str, config: StreamConfig, epoch: int, units: int) -> int:
    """Columns (of ``units`` per turn) to roll sample ``key`` by: a frozen test heading, or a
    random one drawn from (seed, epoch, key)."""
    limit = yaw_limit(config.orientation)
    if config.headings == "frozen":
        return int(round(-frozen_heading_change(key, config.orientation) / 360 * units))
    rng = np.random.default_rng([config.seed, epoch, int.from_bytes(key.encode()[:16].ljust(16, b"\0"), "big") % 2**63])
    if limit >= 180:
        return int(rng.integers(units))
    return int(round(-rng.uniform(-limit, limit) / 360 * units))


def roll_views(sample: dict, meta: dict, config: StreamConfig, epoch: int) -> float:
    """Roll the panorama and/or its token columns by one heading change; returns the new yaw.

    With cached features the heading is quantised to whole token columns (360 / w_tok degrees) and
    the tokens are those of the unrolled image (an approximation); a panorama alone rolls by pixels.
    """
    width = meta["pano_width"]
    units = sample["grd_dino"].shape[1] if "grd_dino" in sample else width
    shift = roll_columns(sample["key"], config, epoch, units)
    for f in ("grd_dino", "grd_dino_scale"):
        if f in sample:
            sample[f] = np.roll(sample[f], shift, axis=1)
    if "pano" in sample:
        if (shift * width) % units:
            raise StreamError(f"panorama width {width} is not a multiple of its {units} token columns: "
                              "the image and its features cannot be rolled by the same heading")
        sample["pano"][...] = np.roll(sample["pano"], shift * width // units, axis=1)  # in its batch slot
    return float(geometry.wrap_degrees(float(meta["yaw"]) - shift / units * 360.0))
