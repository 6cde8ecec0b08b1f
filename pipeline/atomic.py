"""Atomic file writes: a file is either absent, its old content, or complete; never half-written.

Every writer of the project that replaces a file in place goes through :func:`atomic_write`.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path


def temp_name(path: Path) -> Path:
    """A unique hidden sibling name (``.<name>.tmp-<pid>-<random><suffix>``) for writing ``path``;
    the suffix is kept for writers that insist on one (NumPy's ``.npz``)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")


def atomic_write(path: str | Path, write: Callable[[Path], None], fsync: bool = False) -> None:
    """Call ``write(tmp)`` to fill a temporary sibling, then rename it onto ``path``; the
    temporary file is removed if ``write`` fails. ``fsync``: flush it to disk before the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        write(tmp)
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(data))
