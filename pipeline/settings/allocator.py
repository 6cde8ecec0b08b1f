"""Keep freed memory in the process (glibc malloc), so training steps stop paying page faults.

A CPU training step allocates and frees tensors of a few MB. glibc serves those with ``mmap``
and hands them back with ``munmap`` (or trims the heap), so every step faults its pages in again:
tens of thousands of faults per second. Raising the mmap and trim thresholds keeps the freed
blocks for the next step (the same effect as the ``MALLOC_*`` variables or tcmalloc, which
PyTorch's CPU tuning guide suggests). Elsewhere (macOS, musl, Windows) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # <malloc.h>
MMAP_THRESHOLD_MAX = 32 << 20  # glibc's cap on 64-bit: larger blocks are always mmap-ed
TRIM_THRESHOLD = 1 << 30
TOP_PAD = 64 << 20


def glibc_mallopt():
    """glibc's ``mallopt``, or None where the C library is another."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Set glibc's thresholds for this process; True when they were set."""
    mallopt = glibc_mallopt()
    if mallopt is None:
        return False
    settings = ((M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD))
    return all(mallopt(param, value) == 1 for param, value in settings)
