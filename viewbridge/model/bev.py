"""BEV construction: the ground encoder with the Surface Model, and the satellite BEV."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from viewbridge import geometry
from viewbridge.errors import UserError
from viewbridge.model.config import ModelConfig
from viewbridge.model.deformable import DeformableAttention
from viewbridge.model.descriptor_head import FG2DescriptorHead


def voxel_references(cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised panorama coordinates (N*N, M, 2) of every voxel, and the layer heights (M,).

    Voxels are (east, north) BEV cell centres in the camera frame (forward = the panorama's centre
    column) at M heights relative to the camera; x is the azimuth column, y the elevation row.
    """
    grid = geometry.bev_grid(cfg.bev_n, cfg.extent_m).reshape(-1, 2)
    z = np.linspace(cfg.z_min, cfg.z_max, cfg.heights)
    east = np.repeat(grid[:, :1], cfg.heights, 1)
    north = np.repeat(grid[:, 1:], cfg.heights, 1)
    up = np.broadcast_to(z, east.shape)
    az = np.degrees(np.arctan2(east, north))
    el = np.degrees(np.arctan2(up, np.hypot(east, north) + 1e-6))
    x, y = geometry.angles_to_pano_pixel(az, el, 1.0, 1.0)
    return torch.tensor(np.stack([x, y], -1), dtype=torch.float32), torch.tensor(z, dtype=torch.float32)


class UnitDescriptors(nn.Module):
    """An MLP head whose outputs are L2-normalised."""

    def __init__(self, mlp: nn.Module):
        super().__init__()
        self.mlp = mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(x), dim=-1)


def descriptor_head(cfg: ModelConfig, c_in: int, mlp: nn.Module) -> nn.Module:
    """A view's descriptor head: the config's MLP, or FG2's conv + linear-attention head."""
    if cfg.head == "fg2":
        return FG2DescriptorHead(c_in, cfg.bev_n, cfg.head_channels, cfg.desc_dim, cfg.head_layers, cfg.heads)
    return UnitDescriptors(mlp)


class SurfaceModel(nn.Module):
    """Fuses per-height features into one BEV feature and a surface height (paper Sec. 3.2).

    accumulated: a per-voxel confidence distribution along the height axis is accumulated bottom
    to top; layers are integrated until the cumulative value passes a learnable threshold (the
    surface); features are fused weighted by confidence up to the surface. weighted: a soft sum
    over all layers. max: the maximum-confidence layer only (a hard selection). fg2: FG2's
    ``cross_attention``: features fused by their softmax weights, the argmax layer as the height.
    """

    def __init__(self, d_model: int, mode: str, heights: torch.Tensor, temperature: float = 0.05):
        super().__init__()
        if mode not in ("accumulated", "weighted", "max", "fg2"):
            raise UserError(f"surface mode {mode!r}: expected accumulated, weighted, max or fg2")
        self.mode, self.temperature = mode, temperature
        self.score = nn.Linear(d_model, 1)
        if mode == "accumulated":  # only this mode has a threshold (DDP refuses unused parameters)
            self.threshold = nn.Parameter(torch.tensor(0.0))  # sigmoid(0) = 0.5
        self.register_buffer("z", heights)

    def forward(self, per_height: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Q, M, d) -> fused (B, Q, d) and surface height in metres (B, Q)."""
        p = self.score(per_height).squeeze(-1).softmax(-1)  # confidence distribution, bottom first
        if self.mode == "weighted":
            return (p[..., None] * per_height).sum(-2), (p * self.z).sum(-1)
        if self.mode == "fg2":
            return (p[..., None] * per_height).sum(-2), self.z[p.argmax(-1)]
        if self.mode == "max":
            hard = F.one_hot(p.argmax(-1), p.shape[-1]).to(p.dtype)
            w = hard + p - p.detach()  # straight-through
            return (w[..., None] * per_height).sum(-2), (hard * self.z).sum(-1)
        before = torch.cumsum(p, -1) - p  # cumulative confidence below each layer
        theta = torch.sigmoid(self.threshold)
        below_surface = torch.sigmoid((theta - before) / self.temperature)  # 1 until the surface
        w = p * below_surface
        fused = (w[..., None] * per_height).sum(-2) / (w.sum(-1, keepdim=True) + 1e-6)
        surface = below_surface - torch.cat([below_surface[..., 1:], torch.zeros_like(p[..., :1])], -1)
        surface = surface / (surface.sum(-1, keepdim=True) + 1e-6)
        return fused, (surface * self.z).sum(-1)


ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU}


class GroundLayer(nn.Module):
    """Self-attention over the BEV queries, cross-attention into the panorama at every height fused by
    the Surface Model, an FFN; each followed by a residual and a LayerNorm (FG2's layer order)."""

    def __init__(self, cfg: ModelConfig, heights: torch.Tensor):
        super().__init__()
        d = cfg.d_model
        shared, drop = cfg.height_offsets == "shared", cfg.attn_dropout
        self.self_attn = DeformableAttention(d, cfg.heads, 1, cfg.points, wrap_x=False, dropout=drop)
        self.cross_attn = DeformableAttention(d, cfg.heads, cfg.heights, cfg.points, wrap_x=True,
                                              shared_refs=shared, dropout=drop)
        self.surface = SurfaceModel(d, cfg.surface, heights)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        hidden = cfg.ffn_dim or 2 * d
        self.ffn = nn.Sequential(nn.Linear(d, hidden), ACTIVATIONS[cfg.activation](), nn.Linear(hidden, d))
        self.n = cfg.bev_n

    def forward(self, q, pos, bev_ref, voxel_ref, pano):
        b = q.shape[0]
        q_pos = q if pos is None else q + pos
        q = self.norm1(q + self.self_attn(q_pos, bev_ref, q_pos.view(b, self.n, self.n, -1))[:, :, 0])
        q_pos = q if pos is None else q + pos
        fused, height = self.surface(self.cross_attn(q_pos, voxel_ref, pano))
        q = self.norm2(q + fused)
        return self.norm3(q + self.ffn(q)), height


class GroundBEV(nn.Module):
    """Voxel queries (registered parameters) over the camera, attending into panorama tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        voxel_ref, heights = voxel_references(cfg)
        self.register_buffer("voxel_ref", voxel_ref)
        axis = (torch.arange(cfg.bev_n, dtype=torch.float32) + 0.5) / cfg.bev_n
        yy, xx = torch.meshgrid(axis, axis, indexing="ij")
        self.register_buffer("bev_ref", torch.stack([xx, yy], -1).view(-1, 1, 2))
        shape = (cfg.bev_n**2, cfg.d_model)
        self.queries = nn.Parameter(torch.rand(shape) if cfg.query_init == "uniform" else torch.randn(shape) * 0.02)
        self.pos = nn.Parameter(torch.randn(shape) * 0.02) if cfg.query_pos == "learned" else None
        # projected: tokens enter at unit scale, or small learned queries would swamp the panorama's content
        self.input = (nn.Identity() if cfg.token_input == "raw" else
                      nn.Sequential(nn.LayerNorm(cfg.feature_dim), nn.Linear(cfg.feature_dim, cfg.d_model)))
        self.layers = nn.ModuleList(GroundLayer(cfg, heights) for _ in range(cfg.layers))
        self.head = descriptor_head(cfg, cfg.d_model, nn.Sequential(
            nn.Linear(cfg.d_model, cfg.d_model), nn.GELU(), nn.Linear(cfg.d_model, cfg.desc_dim)))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, h, w, C) -> descriptors (B, N*N, c) and surface heights (B, N*N)."""
        pano = self.input(tokens)
        q = self.queries.expand(tokens.shape[0], -1, -1)
        height = None
        for layer in self.layers:
            q, height = layer(q, self.pos, self.bev_ref, self.voxel_ref, pano)
        return self.head(q), height


class SatelliteBEV(nn.Module):
    """Satellite tokens sampled at the BEV cell centres using the known GSD, then projected."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.register_buffer("grid_m", torch.tensor(geometry.bev_grid(cfg.bev_n, cfg.extent_m),
                                                    dtype=torch.float32).view(-1, 2))
        self.proj = descriptor_head(cfg, cfg.feature_dim, nn.Sequential(
            nn.LayerNorm(cfg.feature_dim), nn.Linear(cfg.feature_dim, cfg.d_model), nn.GELU(),
            nn.Linear(cfg.d_model, cfg.d_model), nn.GELU(), nn.Linear(cfg.d_model, cfg.desc_dim)))

    def forward(self, tokens: torch.Tensor, gsd: torch.Tensor, sat_size: torch.Tensor,
                shift_m: torch.Tensor | None = None) -> torch.Tensor:
        """tokens (B, h, w, C) of the whole crop -> descriptors (B, N*N, c). ``shift_m`` (B, 2):
        the grid's centre in (east, north) metres from the crop centre (default: the centre)."""
        extent = (gsd * sat_size)[:, None]  # metres covered by the crop
        grid = self.grid_m[None] if shift_m is None else self.grid_m[None] + shift_m[:, None]
        x = 0.5 + grid[..., 0] / extent
        y = 0.5 - grid[..., 1] / extent
        loc = torch.stack([x, y], -1)[:, :, None]  # (B, N*N, 1, 2)
        sampled = F.grid_sample(tokens.permute(0, 3, 1, 2), loc * 2 - 1, align_corners=False)
        return self.proj(sampled[..., 0].transpose(1, 2))
