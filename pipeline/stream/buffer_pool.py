"""Reusable batch arrays for the stream's collation in one process.

A fresh batch of images is 50-150 MB: allocating it costs tens of thousands of page faults, and
in a process with decode threads those faults and the unmapping serialise the threads. The pool
hands a buffer out again only when nothing outside the pool refers to it any more (every tensor
and view made from it is gone), so reuse never changes a batch that a consumer still holds; a
consumer that keeps every batch simply gets fresh buffers.
"""

from __future__ import annotations

import sys
import threading

import numpy as np


def _free_refs() -> int:
    """What ``getrefcount`` reports for an array that only a list holds, read the way ``take``
    reads it (2 on CPython 3.11; measured rather than assumed, as interpreters count differently)."""
    held = [np.empty(0)]
    return sys.getrefcount(held[0])


_FREE_REFS = _free_refs()


class BufferPool:
    def __init__(self, per_shape: int = 4):
        self.per_shape = per_shape
        self._buffers: dict[tuple, list[np.ndarray]] = {}
        self._lock = threading.Lock()

    def take(self, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """A (B, ...) array of ``shape`` and ``dtype`` that no one else holds; contents undefined."""
        key = (tuple(shape), np.dtype(dtype).str)
        with self._lock:
            buffers = self._buffers.setdefault(key, [])
            for i in range(len(buffers)):
                if sys.getrefcount(buffers[i]) == _FREE_REFS:
                    return buffers[i]
            fresh = np.empty(shape, dtype)
            if len(buffers) < self.per_shape:
                buffers.append(fresh)
            return fresh
