"""Output folders: ours or refused, one job at a time, no silent rebuild of another dataset.

Ownership (:func:`claim_output`): every folder a command creates carries ``.viewbridge-output.json``
(which command made it, when). A new or empty folder is claimed; a non-empty folder without the
marker belongs to someone else and is refused before anything in it is touched, by ``prepare``,
``build-cvfm``, ``synth``, ``report``, ``audit-labels`` and ``publish`` alike.

Policy (docs/architecture.md): ``prepare`` holds ``<out>/.prepare.lock`` while it runs. The file
is created exclusively (``O_CREAT | O_EXCL``) and names the holder (host, pid, start time,
dataset, config hash). A second job refuses with that name. A lock is stale, and taken over, when
its holder ran on this host and that pid is gone, or when the file is unreadable (a crash while
writing it); a lock from another host is never guessed stale: the message says how to remove it.
An output folder whose images were made with another dataset or config is refused unless
``overwrite`` discards it.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from pathlib import Path

from pipeline.storage.commits import marker_files
from pipeline.storage.shards import read_json_object, write_json_atomic
from viewbridge.errors import UserError

LOCK_NAME = ".prepare.lock"
OWNER_MARKER = ".viewbridge-output.json"


class OutputBusyError(UserError):
    pass


class ForeignFolderError(UserError):
    """An output folder that this tool did not make."""


def claim_output(out: Path, command: str) -> None:
    """Make ``out`` ours (a new or empty folder gets the marker) or refuse it (a non-empty folder
    without the marker, or something that is not a folder); a folder with the marker is ours."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ForeignFolderError(f"{out}: exists and is not a folder; choose a folder for --out")
    marker = out / OWNER_MARKER
    if marker.is_file() and not marker.is_symlink():
        return
    if out.is_dir() and any(out.iterdir()):
        raise ForeignFolderError(f"{out}: a non-empty folder that pipeline did not make (it has no {OWNER_MARKER}); "
                                 "nothing in it was changed. Choose a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(marker, owner_marker(command))


def owner_marker(command: str) -> dict:
    """The content of :data:`OWNER_MARKER` for a folder ``command`` makes."""
    return {"made_by": "viewbridge", "command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(path: Path) -> dict | None:
    """The lock's content, or None when it is unreadable (treated as stale)."""
    holder = read_json_object(path)
    return holder if holder is not None and isinstance(holder.get("pid"), int) else None


@contextlib.contextmanager
def output_lock(out: Path, dataset: str, chash: str):
    """Hold the output folder's lock for the duration of a job."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    me = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
          "dataset": dataset, "config_hash": chash}
    # the lock appears whole: written to a file of our own, then hard-linked into place (atomic, and
    # refused when the lock exists), so no job ever reads a half-written lock and takes it for stale
    mine = out / f".{LOCK_NAME}.{socket.gethostname()}.{os.getpid()}"
    mine.write_text(json.dumps(me))
    try:
        for _ in range(3):
            try:
                os.link(mine, path)
            except FileExistsError:
                holder = _holder(path)
                if holder is not None and (holder.get("host") != me["host"] or _alive(holder["pid"])):
                    raise OutputBusyError(
                        f"{out}: another prepare job is writing here (pid {holder['pid']} on {holder.get('host')}, "
                        f"started {holder.get('started')}, dataset {holder.get('dataset')}, config "
                        f"{str(holder.get('config_hash'))[:12]}); wait for it, or remove {path} if that job is dead"
                    ) from None
                path.unlink(missing_ok=True)  # stale (its holder is gone) or garbage from an older version
                continue
            break
        else:
            raise OutputBusyError(f"{path}: could not take the lock (it keeps reappearing)")
    finally:
        mine.unlink(missing_ok=True)
    try:
        yield
    finally:
        if _holder(path) == me:
            path.unlink(missing_ok=True)


def check_not_foreign(out: Path, dataset: str, chash: str, source: dict | None = None) -> None:
    """Refuse an output folder that holds a dataset made from another dataset or config, or from
    other label files (``source``: this run's source info, with ``label_folder`` and
    ``split_fingerprint``)."""
    found = read_json_object(out / "manifest.json")
    earlier = found.get("source") if found else None
    if source and isinstance(earlier, dict) and earlier.get("split_fingerprint") not in (
            None, source.get("split_fingerprint")):
        before, now = str(earlier.get("split_fingerprint"))[:12], str(source.get("split_fingerprint"))[:12]
        raise OutputBusyError(f"{out}: was built from the labels in {earlier.get('label_folder')} (fingerprint "
                              f"{before}); this run reads {source.get('label_folder')} (fingerprint {now}). "
                              "Pass --overwrite to rebuild from these labels, or choose another --out")
    if found is None:
        marker = next(iter(marker_files(out, "images")), None)
        found = read_json_object(marker) if marker else None
    if found is None:
        return
    other_dataset, other_hash = found.get("dataset"), found.get("config_hash")
    if (other_dataset not in (None, dataset)) or (other_hash and other_hash != chash):
        raise OutputBusyError(f"{out}: holds a dataset made from {other_dataset or 'another run'} with config "
                              f"{str(other_hash)[:12]}, not {dataset} with config {chash[:12]}; pass "
                              "--overwrite to discard it, or choose another --out")
