"""Checkpoints that cannot run code when loaded.

A checkpoint is a ``torch.save`` file of tensors and plain containers (the model's and the
optimiser's state, the random generators), loaded only with ``torch.load(weights_only=True)``,
whose unpickler builds tensors, numbers, strings, lists and dicts and nothing else. Everything
else it records (configs, the dataset it was trained on, the stream's position) is one JSON
string under ``meta``. A file that needs more than that to load is refused with one line:
checkpoints travel between people and clusters as freely as datasets.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import torch

from viewbridge.errors import UserError

FORMAT = "viewbridge-checkpoint/1"


class CheckpointError(UserError):
    """A checkpoint that cannot be used: refused, unreadable, or made for something else."""


def save_checkpoint(path: str | Path, tensors: dict, meta: dict) -> None:
    """Write ``tensors`` (state dicts, tensors) and ``meta`` (JSON) atomically to ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.vbtmp-{os.getpid()}")  # pipeline.storage.atomic's naming
    try:
        torch.save({"format": FORMAT, "meta": json.dumps(meta, sort_keys=True), **tensors}, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[dict, dict]:
    """(tensors, meta) of a checkpoint; :class:`CheckpointError` for anything that is not one."""
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as err:
        detail = str(err).split("\n\n")[-1].strip().splitlines()[0][:160]
        raise CheckpointError(f"{path}: refused: the file holds Python objects beyond tensors and plain values, "
                              f"which could run code when loaded ({detail})") from None
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a readable checkpoint ({str(err).splitlines()[0][:160]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or not isinstance(ckpt.get("meta"), str):
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path}: not a ViewBridge checkpoint (format {found!r}, expected {FORMAT!r}; "
                              "checkpoints from before that format must be retrained)")
    try:
        meta = json.loads(ckpt.pop("meta"))
    except (ValueError, RecursionError):
        raise CheckpointError(f"{path}: its metadata is not valid JSON") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: its metadata is not a JSON object")
    return ckpt, meta
