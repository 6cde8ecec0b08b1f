"""3-DoF pose from correspondences: weighted Procrustes and RANSAC.

Convention (viewbridge.geometry): ``q = R p + t`` maps satellite-frame points p to ground-frame
points q; ``R = rotation(yaw)``.
"""

from __future__ import annotations

import torch


def rotation_matrix(theta: torch.Tensor) -> torch.Tensor:
    """(..., 2, 2) rotation by ``theta`` radians, counter-clockwise in (east, north) axes."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def weighted_procrustes(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, eps: float = 1e-9):
    """Rigid (R, t) minimising sum w |R p + t - q|^2 for (B, K, 2) points and (B, K) weights.

    Closed form in 2-D (no SVD, so no reflection and well-defined gradients): the angle is
    atan2 of the weighted cross and dot terms of the centred sets. Degenerate inputs (all points
    equal, or zero weights) give the identity rotation and the translation of the centroids.
    """
    w = w.clamp_min(0)
    wn = w / (w.sum(-1, keepdim=True) + eps)
    pc = (wn[..., None] * p).sum(-2)
    qc = (wn[..., None] * q).sum(-2)
    p0, q0 = p - pc[:, None], q - qc[:, None]
    dot = (wn * (p0 * q0).sum(-1)).sum(-1)
    cross = (wn * (p0[..., 0] * q0[..., 1] - p0[..., 1] * q0[..., 0])).sum(-1)
    theta = torch.atan2(cross, dot + eps * (dot.abs() < eps))
    r = rotation_matrix(theta)
    t = qc - torch.einsum("bij,bj->bi", r, pc)
    return r, t


def weighted_translation(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, r: torch.Tensor, eps: float = 1e-9):
    """(R, t) with R given (known orientation): t = weighted mean of q - R p."""
    wn = w.clamp_min(0) / (w.clamp_min(0).sum(-1, keepdim=True) + eps)
    t = (wn[..., None] * (q - torch.einsum("bij,bkj->bki", r, p))).sum(-2)
    return r, t


@torch.no_grad()
def ransac(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor, iterations: int = 100, sample: int = 256,
           threshold: float = 2.5, generator: torch.Generator | None = None, refine: int = 10,
           r_known: torch.Tensor | None = None, replacement: bool = False):
    """RANSAC over weighted Procrustes hypotheses (paper suppl. D: 100 x 256 pairs, 2.5 m).

    Each hypothesis fits ``sample`` pairs drawn by weight (without replacement, as FG2's
    ``torch.multinomial``, unless ``replacement``); the score is the summed weight of the
    inliers; the best hypothesis is refitted on its inliers until the inlier set stops changing
    (local optimisation, at most ``refine`` rounds). With ``r_known`` only translations are fitted.
    """

    def fit(pp, qq, ww, rr=None):
        if r_known is None:
            return weighted_procrustes(pp, qq, ww)
        return weighted_translation(pp, qq, ww, r_known if rr is None else rr)

    b, k, _ = p.shape
    probs = w.clamp_min(1e-12)
    idx = torch.multinomial(probs.repeat_interleave(iterations, 0), min(sample, k), replacement=replacement,
                            generator=generator).view(b, iterations, -1)
    gather = lambda x: torch.gather(x[:, None].expand(-1, iterations, -1, *x.shape[2:]), 2,  # noqa: E731
                                    idx.view(b, iterations, -1, *([1] * (x.dim() - 2))).expand(
                                        -1, -1, -1, *x.shape[2:]))
    ps, qs, ws = gather(p), gather(q), gather(w)
    r_rep = None if r_known is None else r_known.repeat_interleave(iterations, 0)
    r, t = fit(ps.flatten(0, 1), qs.flatten(0, 1), ws.flatten(0, 1), r_rep)
    r, t = r.view(b, iterations, 2, 2), t.view(b, iterations, 2)
    residual = (torch.einsum("bhij,bkj->bhki", r, p) + t[:, :, None] - q[:, None]).norm(dim=-1)
    inliers = residual < threshold
    score = (inliers * w[:, None]).sum(-1)
    best = score.argmax(-1)
    mask = inliers[torch.arange(b), best]
    for _ in range(refine):
        r_best, t_best = fit(p, q, w * mask)
        new = (torch.einsum("bij,bkj->bki", r_best, p) + t_best[:, None] - q).norm(dim=-1) < threshold
        if torch.equal(new, mask):
            break
        mask = new
    return fit(p, q, w * mask)
