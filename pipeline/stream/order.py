"""One global order per epoch, and its partition over ranks and DataLoader workers.

The epoch's order: the split's shards in a seeded order (seed, epoch), their samples laid end to
end (N positions), and the positions permuted inside consecutive windows of ``window`` samples
(seeded by seed, epoch and the window). Global batch ``g`` is positions ``[g B, (g + 1) B)``.

Rank ``r`` of ``world`` takes global batches ``start + r, start + r + world, ...``, so after every
rank has delivered ``k`` batches, exactly the global batches ``[start, start + k world)`` are done:
progress is a prefix of one order, whatever the world size, and a run resumes on another world size
from rank 0's count. ``even="pad"`` rounds the batch count up to a multiple of ``world`` with batches
that wrap around to the start (``is_pad``; fewer than ``world`` batches); ``even="drop"`` keeps whole
batches only and rounds down (fewer than ``world`` batches plus the last partial one left out). Every
rank yields the same number of batches (DDP never hangs). A rank's batch ``j`` is read by DataLoader
worker ``j mod W``, and the DataLoader hands batches out round-robin, so the sequence of batches a
rank sees does not depend on the number of workers.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np


def shard_order(count: int, shuffle: bool, seed: int, epoch: int) -> list[int]:
    """Indices of the split's shards in the epoch's order."""
    order = list(range(count))
    if shuffle:
        random.Random(f"{seed}/{epoch}/shards").shuffle(order)
    return order


def batch_ids(total: int, batch_size: int, start: int, rank: int, world: int, even: str) -> list[int]:
    """The global batches rank ``rank`` delivers, in order, from global batch ``start`` on."""
    whole = total // batch_size if even == "drop" else math.ceil(total / batch_size)
    left = max(whole - start, 0)
    rounds = left // world if even == "drop" else math.ceil(left / world)
    return [start + rank + k * world for k in range(rounds)]


@dataclass
class EpochOrder:
    """Positions of one epoch: ``counts`` samples per shard in epoch order."""

    counts: list[int]
    batch_size: int
    window: int
    shuffle: bool
    seed: int
    epoch: int
    _offsets: np.ndarray = field(init=False, repr=False)
    _windows: dict = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self):
        self._offsets = np.cumsum([0, *self.counts])

    @property
    def total(self) -> int:
        return int(self._offsets[-1])

    def batch(self, g: int) -> list[tuple[int, int, bool]]:
        """(shard position in the epoch order, sample index in that shard, is_pad) of global batch ``g``;
        a batch past the real ones wraps around to the start."""
        total = self.total
        lo = g * self.batch_size
        if lo >= total:  # a padding batch
            return [(*self.sample(p % total), True) for p in range(lo, lo + self.batch_size)]
        return [(*self.sample(p), False) for p in range(lo, min(lo + self.batch_size, total))]

    def sample(self, position: int) -> tuple[int, int]:
        """The (shard position, in-shard index) at a position of the epoch's order."""
        q = self._permuted(position) if self.shuffle else position
        shard = int(np.searchsorted(self._offsets, q, side="right") - 1)
        return shard, int(q - self._offsets[shard])

    def _permuted(self, position: int) -> int:
        w, offset = divmod(position, self.window)
        if w not in self._windows:
            if len(self._windows) > 64:
                self._windows.clear()
            size = min(self.window, self.total - w * self.window)
            self._windows[w] = np.random.default_rng([self.seed, self.epoch, w]).permutation(size)
        return w * self.window + int(self._windows[w][offset])
