"""Batches on the model's device: tensors moved, int8 tokens dequantised there."""

from __future__ import annotations

import torch


def dequantize_tokens(batch: dict) -> dict:
    """int8 tokens with their per-token ``<field>_scale`` -> float16 on whatever device they are:
    ``float16(float32(q) * float32(scale))``, the same numbers as the CPU decode."""
    out = dict(batch)
    for f in [k[: -len("_scale")] for k in batch if k.endswith("_scale")]:
        scale = out.pop(f"{f}_scale")
        out[f] = (out[f].to(torch.float32) * scale.to(torch.float32)).to(torch.float16)
    return out


def batch_to(batch: dict, device: str) -> dict:
    """Tensors of ``batch`` on ``device`` (non-blocking), int8 tokens dequantised after the copy."""
    moved = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
    return dequantize_tokens(moved)
