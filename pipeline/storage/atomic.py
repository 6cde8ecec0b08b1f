"""Atomic file writes: a file is either absent, its old content, or complete; never half-written.

Every writer of the project that replaces a file in place goes through :func:`atomic_write`.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

TEMP_TAG = "vbtmp"  # what marks a temporary file as this tool's: only such files are ever cleaned up


def temp_name(path: Path) -> Path:
    """A unique hidden sibling name (``.<name>.vbtmp-<pid>-<random><suffix>``) for writing ``path``;
    the suffix is kept for writers that insist on one (NumPy's ``.npz``)."""
    return path.with_name(f".{path.name}.{TEMP_TAG}-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")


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


def write_image_atomic(path: str | Path, image, params: tuple[int, ...] = ()) -> None:
    """Encode ``image`` (OpenCV BGR) by the file's extension and write it atomically, its folder made
    if missing; an image that cannot be encoded raises instead of leaving nothing behind silently
    (``cv2.imwrite`` returns False for a missing folder and writes nothing)."""
    import cv2

    from viewbridge.errors import UserError

    try:
        ok, encoded = cv2.imencode(Path(path).suffix, image, list(params))
    except cv2.error:
        ok = False
    if not ok:
        raise UserError(f"{path}: cannot write an image with this extension (expected .png or .jpg)")
    write_bytes_atomic(path, encoded.tobytes())
