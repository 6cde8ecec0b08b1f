"""The stream's options, checked once (:class:`StreamConfig`), and the small rules they name:
orientation limits, frozen test headings, key lists, the rank and world size."""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from viewbridge.errors import UserError


class StreamError(UserError):
    pass


@dataclass(frozen=True)
class StreamConfig:
    manifest_url: str
    split: str
    fields: tuple[str, ...] = ("pano", "sat", "meta")
    batch_size: int = 24
    shuffle: bool = True
    seed: int = 0
    orientation: str = "known"  # known | unknown | a limit in degrees such as "20" (+-20 deg)
    even: str = "pad"  # pad | drop
    shuffle_buffer: int = 256  # the shuffle window: positions are permuted within windows of this many samples
    prefetch_shards: int = 2  # shards each worker opens (fetches, verifies, indexes) ahead of the one it reads
    cache_dir: str | None = None
    cache_bytes: int | None = None
    allow_unsafe: bool = False
    decode_threads: int = 1  # decode a batch's samples in threads (OpenCV releases the GIL)
    verify: str = "once"  # local shards: "once" (re-hash only when changed) | "always"
    headings: str = "random"  # random: drawn per (seed, epoch, key) | frozen: frozen_heading_change(key, orientation)
    dequantize: str = "cpu"  # int8 tokens: cpu (float16 batches) | device (int8 + <field>_scale; viewbridge.batch)
    cities: tuple[str, ...] | None = None  # only the split's samples of these cities
    keys: tuple[str, ...] | None = None  # only these samples of the split (each must be in it)
    manifest: dict | None = field(default=None, compare=False, repr=False)  # already loaded (pipeline.storage.dataset)

    def __post_init__(self):
        """Refuse argument values the stream cannot honour, saying what is allowed."""
        checks = (
            (_positive_int(self.batch_size), f"batch_size={self.batch_size!r}: expected an integer >= 1"),
            (_positive_int(self.decode_threads), f"decode_threads={self.decode_threads!r}: expected an integer >= 1"),
            (_positive_int(self.shuffle_buffer), f"shuffle_buffer={self.shuffle_buffer!r}: expected an integer >= 1"),
            (_positive_int(self.prefetch_shards), f"prefetch_shards={self.prefetch_shards!r}: expected an int >= 1"),
            (self.verify in ("once", "always"), f"verify={self.verify!r}: expected 'once' or 'always'"),
            (self.even in ("pad", "drop"), f"even={self.even!r}: expected 'pad' or 'drop'"),
            (self.headings in ("random", "frozen"), f"headings={self.headings!r}: expected 'random' or 'frozen'"),
            (self.dequantize in ("cpu", "device"), f"dequantize={self.dequantize!r}: expected 'cpu' or 'device'"),
        )
        for ok, message in checks:
            if not ok:
                raise StreamError(message)
        yaw_limit(self.orientation)


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


@dataclass
class ShardRef:
    name: str
    count: int  # samples complete in every requested stage
    urls: dict[str, list[tuple[str, str, int]]]  # stage -> (url, sha256, bytes) of each tar part, in order
    skip_keys: frozenset = field(default_factory=frozenset)
    keep_keys: frozenset | None = None  # a filtered stream: only these keys of the shard


ORIENTATIONS = ("known", "unknown")


def yaw_limit(orientation: str) -> float:
    """Maximum |yaw change| in degrees for an orientation setting (0: known, 180: unknown)."""
    if orientation == "known":
        return 0.0
    if orientation == "unknown":
        return 180.0
    try:
        limit = float(orientation)
    except ValueError:
        limit = math.nan
    if not 0 < limit <= 180:  # also refuses nan and inf
        raise StreamError(f"orientation {orientation!r}: expected known, unknown or a limit in "
                          "degrees in (0, 180] such as 20 or 30")
    return limit


def frozen_heading_change(key: str, orientation: str) -> float:
    """The frozen test-time heading change (degrees) of sample ``key`` under a protocol.

    Every run and every user gets the same value: ``u`` is the first 8 bytes of
    ``sha256("<orientation>:<key>")`` as a fraction of 2**64, and the change is uniform in
    ``[-limit, limit)``: +-180 deg for ``unknown``, +-20 / +-30 deg for ``20`` / ``30``.
    """
    limit = yaw_limit(orientation)
    digest = hashlib.sha256(f"{orientation}:{key}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    return (2 * u - 1) * limit


def key_list(value, name: str) -> tuple[str, ...]:
    """A filter's values: a list, a comma-separated string, or (``keys``) a file of one key per line."""
    if isinstance(value, (str, Path)) and name == "keys" and Path(value).is_file():
        return tuple(line.strip() for line in Path(value).read_text().splitlines() if line.strip())
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    if isinstance(value, (list, tuple, set, frozenset)) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise StreamError(f"{name}={value!r}: expected a list of names, a comma-separated string"
                      f"{' or a file of keys' if name == 'keys' else ''}")


def dist_info(rank: int | None, world: int | None) -> tuple[int, int]:
    """Rank and world size from arguments, torch.distributed, or RANK/WORLD_SIZE."""
    if rank is None or world is None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        else:
            rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if not _positive_int(world) or not (isinstance(rank, int) and not isinstance(rank, bool) and 0 <= rank < world):
        raise StreamError(f"rank={rank!r}, world_size={world!r}: expected integers with 0 <= rank < world_size")
    return rank, world
