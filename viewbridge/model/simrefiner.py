"""SimRefiner (paper Sec. 3.3): residual refinement of the similarity matrix, dustbin, dual softmax."""

from __future__ import annotations

import torch
from torch import nn

from viewbridge.model.config import ModelConfig


class SimRefiner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        n2 = cfg.bev_n**2
        self.n, self.cfg = cfg.bev_n, cfg
        c = cfg.refiner_channels
        if cfg.refiner and cfg.refiner_local:  # 3-layer Conv3D over the (N, N, N^2) similarity cube
            self.local = nn.Sequential(nn.Conv3d(1, c, 3, padding=1), nn.ReLU(),
                                       nn.Conv3d(c, c, 3, padding=1), nn.ReLU(),
                                       nn.Conv3d(c, 1, 3, padding=1))
            nn.init.zeros_(self.local[-1].weight)
            nn.init.zeros_(self.local[-1].bias)
        if cfg.refiner and cfg.refiner_global:  # row-wise MLP
            self.global_mlp = nn.Sequential(nn.Linear(n2, cfg.refiner_hidden), nn.ReLU(),
                                            nn.Linear(cfg.refiner_hidden, n2))
            nn.init.zeros_(self.global_mlp[-1].weight)
            nn.init.zeros_(self.global_mlp[-1].bias)
        if cfg.refiner and cfg.refiner_gate:  # one confidence per query row
            self.gate = nn.Sequential(nn.Linear(n2, 64), nn.ReLU(), nn.Linear(64, 1))
        if cfg.dustbin == "scalar":  # FG2: one learned score for every dustbin entry and the corner
            self.bin_score = nn.Parameter(torch.tensor(1.0))
        else:  # one score per BEV cell and direction, and the corner
            self.bin_row = nn.Parameter(torch.ones(n2))
            self.bin_col = nn.Parameter(torch.ones(n2))
            self.bin_corner = nn.Parameter(torch.tensor(1.0))

    def bins(self, n2: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(row dustbin (n2,), column dustbin (n2,), corner ()) scores."""
        if self.cfg.dustbin == "scalar":
            return self.bin_score.expand(n2), self.bin_score.expand(n2), self.bin_score
        return self.bin_row, self.bin_col, self.bin_corner

    def refine(self, s: torch.Tensor) -> torch.Tensor:
        if not self.cfg.refiner:
            return s
        b, n2, _ = s.shape
        delta = torch.zeros_like(s)
        if hasattr(self, "local"):
            delta = delta + self.local(s.view(b, 1, self.n, self.n, n2)).view(b, n2, n2)
        if hasattr(self, "global_mlp"):
            delta = delta + self.global_mlp(s)
        alpha = torch.sigmoid(self.gate(s)) if hasattr(self, "gate") else torch.ones_like(s[..., :1])
        return s + alpha * delta

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """Raw similarity (B, N^2, N^2) -> matching probabilities (B, N^2, N^2)."""
        s = self.refine(s)
        b, n2, _ = s.shape
        bin_row, bin_col, corner = self.bins(n2)
        col = bin_col.view(1, n2, 1).expand(b, -1, -1)
        row = torch.cat([bin_row, corner.view(1)]).view(1, 1, n2 + 1).expand(b, -1, -1)
        full = torch.cat([torch.cat([s, col], 2), row], 1)
        return (full.softmax(2) * full.softmax(1))[:, :n2, :n2]
