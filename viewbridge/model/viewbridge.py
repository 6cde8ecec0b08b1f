"""ViewBridge: BEV features of both views, similarity, SimRefiner, weighted Procrustes."""

from __future__ import annotations

import torch
from torch import nn

from viewbridge import geometry
from viewbridge.model.bev import GroundBEV, SatelliteBEV
from viewbridge.model.config import ModelConfig
from viewbridge.model.pose import ransac, rotation_matrix, weighted_procrustes, weighted_translation
from viewbridge.model.simrefiner import SimRefiner


class ViewBridge(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.ground = GroundBEV(cfg)
        self.satellite = SatelliteBEV(cfg)
        self.refiner = SimRefiner(cfg)
        grid = torch.tensor(geometry.bev_grid(cfg.bev_n, cfg.extent_m), dtype=torch.float32).view(-1, 2)
        self.register_buffer("grid_m", grid)  # (east, north) of every BEV cell, both views

    def forward(self, grd_tokens, sat_tokens, gsd, sat_size, sample_matches: bool = False,
                use_ransac: bool = False, generator: torch.Generator | None = None,
                known_yaw: torch.Tensor | None = None, sat_shift_m: torch.Tensor | None = None) -> dict:
        """``known_yaw`` (B,) degrees: the true heading of a known-orientation batch. With
        ``model.known_yaw: given`` only t is solved; with ``solve`` (FG2) it is not used.
        ``sat_shift_m`` (B, 2): the satellite grid's centre relative to the crop centre (training jitter)."""
        grd, height = self.ground(grd_tokens.float())
        sat = self.satellite(sat_tokens.float(), gsd.float(), sat_size.float(), sat_shift_m)
        s_orig = torch.einsum("bic,bjc->bij", grd, sat) / self.cfg.tau
        probs = self.refiner(s_orig)
        b, n2, _ = probs.shape
        flat = probs.reshape(b, -1)
        k = min(self.cfg.matches, flat.shape[1])
        if sample_matches or self.cfg.eval_matches == "multinomial":  # FG2, training and test
            replacement = self.cfg.match_replacement and sample_matches
            idx = torch.multinomial(flat.detach() + 1e-12, k, replacement=replacement, generator=generator)
        else:  # the "high-confidence correspondences" reading of the paper
            idx = flat.detach().topk(k, dim=1).indices
        weights = torch.gather(flat, 1, idx)
        gi, si = idx // n2, idx % n2
        q, p = self.grid_m[gi], self.grid_m[si]  # ground frame (camera) and satellite frame points
        given = known_yaw is not None and self.cfg.known_yaw == "given"
        r_known = rotation_matrix(torch.deg2rad(known_yaw.float())) if given else None
        if use_ransac:
            r, t = ransac(p.detach(), q.detach(), weights.detach(), generator=generator, r_known=r_known,
                          threshold=self.cfg.ransac_threshold_m, replacement=self.cfg.match_replacement)
        elif r_known is not None:
            r, t = weighted_translation(p, q, weights, r_known)
        else:
            r, t = weighted_procrustes(p, q, weights)
        return {"s_orig": s_orig, "probs": probs, "R": r, "t": t, "grd_height": height,
                "match_grd": gi, "match_sat": si, "match_weight": weights}


def predicted_camera(r: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera position in the satellite metric frame and yaw (deg) from (R, t): c = -R^T t."""
    cam = -torch.einsum("bji,bj->bi", r, t)
    yaw = torch.rad2deg(torch.atan2(r[:, 1, 0], r[:, 0, 0]))
    return cam, yaw

