"""Training losses (paper Sec. 3.4, supplementary B), in the pose convention q = R p + t."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def vce_loss(r_hat, t_hat, r, t, points: int = 100, extent_m: float = 5.0,
             generator: torch.Generator | None = None) -> torch.Tensor:
    """Virtual correspondence error: mean distance between points mapped by the true and the
    predicted pose, for ``points`` points uniform in an ``extent_m`` square about the origin."""
    p = (torch.rand(points, 2, generator=generator, device="cpu").to(r.device) - 0.5) * extent_m
    true = torch.einsum("bij,kj->bki", r, p) + t[:, None]
    pred = torch.einsum("bij,kj->bki", r_hat, p) + t_hat[:, None]
    return (pred - true).norm(dim=-1).mean()


def cell_index(points_m: torch.Tensor, n: int, extent_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest BEV cell (row-major, row 0 north) of metric points, and whether it is on the grid."""
    spacing = extent_m / (n - 1)
    col = torch.round((points_m[..., 0] + extent_m / 2) / spacing).long()
    row = torch.round((extent_m / 2 - points_m[..., 1]) / spacing).long()
    inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    return row.clamp(0, n - 1) * n + col.clamp(0, n - 1), inside


def _sample_cells(b: int, n2: int, count: int, generator, device) -> torch.Tensor:
    """(B, min(count, n2)) distinct cells per row, uniformly without replacement (FG2 samples anchors
    without repeats)."""
    keys = torch.rand(b, n2, generator=generator, device="cpu")
    return keys.argsort(dim=1)[:, :min(count, n2)].to(device)


def first_occurrences(cells: torch.Tensor) -> torch.Tensor:
    """(B, K) bool: True where a row's cell index appears for the first time (de-duplication)."""
    order = torch.sort(cells, dim=1, stable=True)
    new = torch.ones_like(cells, dtype=torch.bool)
    new[:, 1:] = order.values[:, 1:] != order.values[:, :-1]
    return torch.zeros_like(new).scatter(1, order.indices, new)


def matching_loss(s_orig, grid_m, r, t, n: int, extent_m: float, samples: int = 1024,
                  generator: torch.Generator | None = None, sat_valid: torch.Tensor | None = None,
                  anchors: tuple[torch.Tensor, torch.Tensor] | None = None):
    """Bidirectional InfoNCE on the raw similarity; also returns the ground->satellite pairs.

    ``anchors`` (ground cells, satellite cells), each (B, K): FG2's anchors, the sampled predicted
    matches; each direction keeps every anchor cell once and maps it with the true pose. Without
    them, ``samples`` uniform random cells per direction.
    ``sat_valid`` (B, N*N): satellite cells that lie on the crop (a jittered grid can leave it);
    pairs with any other satellite cell are left out."""
    b, n2, _ = s_orig.shape
    gi = _sample_cells(b, n2, samples, generator, s_orig.device) if anchors is None else anchors[0]
    q = grid_m[gi]
    p_true = torch.einsum("bji,bkj->bki", r, q - t[:, None])  # p = R^T (q - t)
    sj, ok = cell_index(p_true, n, extent_m)
    logp = F.log_softmax(s_orig, dim=2)
    g2s = -torch.gather(torch.gather(logp, 1, gi[..., None].expand(-1, -1, n2)), 2, sj[..., None])[..., 0]
    si = _sample_cells(b, n2, samples, generator, s_orig.device) if anchors is None else anchors[1]
    q_true = torch.einsum("bij,bkj->bki", r, grid_m[si]) + t[:, None]
    gj, ok2 = cell_index(q_true, n, extent_m)
    logq = F.log_softmax(s_orig, dim=1)
    s2g = -torch.gather(torch.gather(logq, 2, si[:, None].expand(-1, n2, -1)), 1, gj[:, None])[:, 0]
    if sat_valid is not None:
        ok, ok2 = ok & torch.gather(sat_valid, 1, sj), ok2 & torch.gather(sat_valid, 1, si)
    if anchors is not None:
        ok, ok2 = ok & first_occurrences(gi), ok2 & first_occurrences(si)
    loss = 0.5 * (_masked_mean(g2s, ok) + _masked_mean(s2g, ok2))
    return loss, (gi, p_true, ok)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1)


def height_loss(grd_height, height_map, pairs, gsd, sat_size, k: float = 100.0,
                sat_shift_m: torch.Tensor | None = None) -> torch.Tensor:
    """|predicted ground-BEV surface height - pseudo-height at the true satellite point| / K.

    ``sat_shift_m`` (B, 2): the satellite grid's centre relative to the crop centre."""
    gi, p_true, ok = pairs
    if sat_shift_m is not None:
        p_true = p_true + sat_shift_m[:, None]
    extent = (gsd * sat_size)[:, None]
    x = 0.5 + p_true[..., 0] / extent
    y = 0.5 - p_true[..., 1] / extent
    grid = torch.stack([x, y], -1)[:, :, None] * 2 - 1
    sat_h = F.grid_sample(height_map[:, None].float(), grid, align_corners=False)[:, 0, :, 0]
    grd_h = torch.gather(grd_height, 1, gi)
    return _masked_mean((grd_h - sat_h).abs() / k, ok)
