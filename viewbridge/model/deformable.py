"""Deformable attention in plain PyTorch (grid_sample; no compiled extension).

Sampling locations are normalised image coordinates in [0, 1] with the origin at the top-left
corner (docs/data-format.md), so ``grid_sample(align_corners=False)`` addresses them exactly. With
``wrap_x`` the map is a panorama: x wraps around the seam, bilinear weights included.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from viewbridge.errors import UserError


def sample_points(value: torch.Tensor, loc: torch.Tensor, wrap_x: bool) -> torch.Tensor:
    """Bilinear samples of ``value`` (N, C, H, W) at ``loc`` (N, Q, P, 2) in [0, 1] -> (N, C, Q, P)."""
    if wrap_x:
        w = value.shape[-1]
        value = torch.cat([value[..., -1:], value, value[..., :1]], dim=-1)  # one column each side
        x = (torch.remainder(loc[..., 0], 1.0) * w + 1.0) / (w + 2)
        loc = torch.stack([x, loc[..., 1]], dim=-1)
    return F.grid_sample(value, loc * 2 - 1, mode="bilinear", padding_mode="zeros", align_corners=False)


class DeformableAttention(nn.Module):
    """Each query attends to ``points`` learned offsets around each of its ``refs`` reference points.

    Returns one output per reference point (B, Q, R, d), so callers can fuse them (heights). With
    ``shared_refs`` one set of offsets and weights serves every reference point, as FG2 calls one
    attention module once per height; otherwise each reference point learns its own. ``dropout``
    acts on each output, as in mmcv's ``MultiScaleDeformableAttention``.
    """

    def __init__(self, d_model: int, heads: int, refs: int, points: int, wrap_x: bool,
                 shared_refs: bool = False, dropout: float = 0.0):
        super().__init__()
        if d_model % heads:
            raise UserError(f"d_model {d_model} is not divisible by heads {heads}")
        self.h, self.r, self.k, self.wrap_x = heads, refs, points, wrap_x
        self.learned_refs = 1 if shared_refs else refs
        self.offsets = nn.Linear(d_model, heads * self.learned_refs * points * 2)
        self.weights = nn.Linear(d_model, heads * self.learned_refs * points)
        self.value = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout) if dropout else nn.Identity()
        nn.init.zeros_(self.offsets.weight)
        nn.init.uniform_(self.offsets.bias, -0.02, 0.02)

    def forward(self, query: torch.Tensor, ref: torch.Tensor, value_map: torch.Tensor) -> torch.Tensor:
        """query (B, Q, d); ref (Q, R, 2) or (B, Q, R, 2) in [0, 1]; value_map (B, H, W, d)."""
        b, q, d = query.shape
        h, w = value_map.shape[1:3]
        value = self.value(value_map).view(b, h, w, self.h, d // self.h).permute(0, 3, 4, 1, 2)
        value = value.reshape(b * self.h, d // self.h, h, w)  # projected once for every reference
        if ref.dim() == 3:
            ref = ref.expand(b, -1, -1, -1)
        off = self.offsets(query).view(b, q, self.h, self.learned_refs, self.k, 2)
        loc = ref[:, :, None, :, None, :] + off  # (B, Q, heads, R, K, 2)
        loc = loc.permute(0, 2, 1, 3, 4, 5).reshape(b * self.h, q, self.r * self.k, 2)
        attn = self.weights(query).view(b, q, self.h, self.learned_refs, self.k).softmax(-1)
        attn = attn.expand(-1, -1, -1, self.r, -1)
        attn = attn.permute(0, 2, 1, 3, 4).reshape(b * self.h, 1, q, self.r * self.k)
        sampled = sample_points(value, loc, self.wrap_x) * attn  # (B*heads, C, Q, R*K)
        sampled = sampled.view(b * self.h, d // self.h, q, self.r, self.k).sum(-1)
        out = sampled.view(b, self.h, d // self.h, q, self.r).permute(0, 3, 4, 1, 2).reshape(b, q, self.r, d)
        return self.dropout(self.out(out))
