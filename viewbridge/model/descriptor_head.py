"""FG2's per-view descriptor head, written from its description (docs/fidelity.md):
residual conv blocks in -> 512 -> 256 -> 128, a 3-layer linear-attention transformer (d 128,
8 heads, sine positional encoding), a final 128 -> 128 block, L2-normalised descriptors."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class ResidualBlock(nn.Module):
    """conv3x3 - BN - ReLU - conv3x3 - BN, plus the input (1x1 conv when the width changes)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut = nn.Conv2d(c_in, c_out, 1, bias=False) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, relu: bool = True) -> torch.Tensor:
        out = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))) + self.shortcut(x)
        return F.relu(out) if relu else out


def sine_encoding(channels: int, n: int) -> torch.Tensor:
    """(channels, n, n) 2-D sine / cosine positional encoding: a quarter of the channels each for
    sin x, cos x, sin y, cos y at geometric frequencies."""
    quarter = channels // 4
    freq = torch.exp(torch.arange(quarter, dtype=torch.float32) * (-math.log(10000.0) / max(quarter, 1)))
    pos = torch.arange(n, dtype=torch.float32) + 1
    ax = pos[None, :] * freq[:, None]  # (quarter, n)
    x = torch.cat([ax.sin(), ax.cos()])[:, None, :].expand(-1, n, -1)
    y = torch.cat([ax.sin(), ax.cos()])[:, :, None].expand(-1, -1, n)
    enc = torch.cat([x, y])
    return F.pad(enc, (0, 0, 0, 0, 0, channels - enc.shape[0]))


class LinearAttentionLayer(nn.Module):
    """Self-attention with the elu + 1 kernel (linear in the number of cells), then an MLP."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d, bias=False)
        self.merge = nn.Linear(d, d, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d, 2 * d, bias=False), nn.ReLU(), nn.Linear(2 * d, d, bias=False))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = (t.view(b, n, self.heads, d // self.heads) for t in self.qkv(x).chunk(3, -1))
        q, k = F.elu(q) + 1, F.elu(k) + 1
        kv = torch.einsum("bnhd,bnhe->bhde", k, v / n)
        z = 1 / (torch.einsum("bnhd,bhd->bnh", q, k.sum(1)) + 1e-6)
        message = torch.einsum("bnhd,bhde,bnh->bnhe", q, kv, z).reshape(b, n, d) * n
        message = self.norm1(self.merge(message))
        return x + self.norm2(self.mlp(torch.cat([x, message], -1)))


class FG2DescriptorHead(nn.Module):
    """(B, N*N, c_in) BEV features -> (B, N*N, out) unit descriptors."""

    def __init__(self, c_in: int, n: int, channels: tuple[int, ...] = (512, 256, 128), out: int = 128,
                 layers: int = 3, heads: int = 8):
        super().__init__()
        widths = (c_in, *channels)
        self.n = n
        self.blocks = nn.ModuleList(ResidualBlock(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.register_buffer("pos", sine_encoding(channels[-1], n), persistent=False)
        self.attention = nn.ModuleList(LinearAttentionLayer(channels[-1], heads) for _ in range(layers))
        self.final = ResidualBlock(channels[-1], out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, q, c = x.shape
        x = x.transpose(1, 2).reshape(b, c, self.n, self.n)
        for block in self.blocks:
            x = block(x)
        tokens = (x + self.pos).flatten(2).transpose(1, 2)
        for layer in self.attention:
            tokens = layer(tokens)
        x = self.final(tokens.transpose(1, 2).reshape(b, -1, self.n, self.n), relu=False)
        return F.normalize(x.flatten(2).transpose(1, 2), dim=-1)
