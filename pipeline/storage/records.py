"""Plain records passed between the source, the shard tasks and the manifest."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

PROTOCOLS = ("same_area", "cross_area")
ROLES = ("train", "val", "test")
SPLIT_NAMES = tuple(f"{p}/{r}" for p in PROTOCOLS for r in ROLES)


@dataclass
class Sample:
    """One sample to write: where its inputs are and what its labels say."""

    key: str
    city: str
    pano_path: str  # fsspec path of the panorama
    sat_path: str  # fsspec path of the satellite image
    pano_name: str
    sat_name: str
    lat: float
    lon: float
    cam_x_src: float  # camera position in the source satellite image (pixels)
    cam_y_src: float
    src_gsd: float  # metres per pixel of the source satellite image
    yaw: float  # heading of the source panorama (deg); 0 when north-aligned
    roles: dict[str, str]  # protocol -> "train" | "val" | "test" | "" (not in that protocol)
    source: str  # the label line that produced the sample, "file:line"
    sat_index: int = 0  # 0 positive, 1..3 semi-positives
    extra: dict = field(default_factory=dict)

    @property
    def group(self) -> str:
        """Shard group: samples of one group share every protocol split membership."""
        parts = [self.city] + [f"{p}_{self.roles.get(p) or 'none'}" for p in PROTOCOLS]
        return "-".join(parts).replace("same_area", "sa").replace("cross_area", "ca")


@dataclass
class QuarantineRow:
    """An input sample that was not written, and why (docs/data-format.md)."""

    key: str
    source: str
    reason: str
    detail: str


class BadInput(Exception):
    """A sample's input is unusable; carries a stable reason code."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


def in_validation_fold(protocol: str, seed: int, key: str, fraction: float) -> bool:
    """Deterministic, order-independent validation fold: a seeded hash of the key."""
    digest = hashlib.sha256(f"{seed}/{protocol}/{key}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction
