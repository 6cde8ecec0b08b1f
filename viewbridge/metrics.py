"""Metrics of the paper's tables.

CVFM matching (paper Sec. 4.1, Tab. 3; supplementary E). For every pair, the top-N matches by
rank are scored. A match is *correct at t px* when its ground point lies in the valid area and its
satellite point is within t satellite pixels (Euclidean, stored satellite image) of the ground
truth of that ground point. The ground truth of a ground point is the field value of the depth
pixel that contains it. Percentages and Valid are over N matches per pair: a pair with fewer than
N predicted matches (or none) has the missing ones counted as incorrect and not valid. Valid is
the share of matches whose ground point lies in the valid area.

Dense maps (supplementary, "Dense Cross-View Matching"): the percentages are a precision, the share
of *predicted* correspondences within the threshold (a prediction outside the valid area is not
correct), as for sparse matches; Valid is the share of predictions in the valid area; the recall
over valid ground-truth pixels is an extra column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewbridge.errors import UserError

THRESHOLDS_PX = (5, 10, 15)


@dataclass
class MatchScore:
    n_matches: int
    pct_5px: float
    pct_10px: float
    pct_15px: float
    valid: float
    pairs: int
    method: str = ""
    recall_15px: float | None = None  # dense maps only
    predictions: int | None = None  # dense maps only: predicted correspondences

    def row(self) -> dict:
        return {"method": self.method, "n_matches": self.n_matches, "pct_5px": self.pct_5px,
                "pct_10px": self.pct_10px, "pct_15px": self.pct_15px, "valid": self.valid,
                "recall_15px": self.recall_15px, "predictions": self.predictions}


def ground_truth_at(grd_xy: np.ndarray, field_xy: np.ndarray, valid: np.ndarray,
                    pano_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(satellite ground truth (N, 2), in the valid area (N,)) for ground points (N, 2)."""
    h, w = valid.shape
    j = np.floor(grd_xy[:, 0] * w / pano_wh[0]).astype(int)
    i = np.floor(grd_xy[:, 1] * h / pano_wh[1]).astype(int)
    inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
    jc, ic = np.clip(j, 0, w - 1), np.clip(i, 0, h - 1)
    return field_xy[ic, jc], inside & valid[ic, jc]


def pair_counts(grd_xy: np.ndarray, sat_xy: np.ndarray, field_xy: np.ndarray, valid: np.ndarray,
                pano_wh: tuple[int, int], thresholds=THRESHOLDS_PX) -> dict:
    """Correct matches per threshold and valid matches, for one pair's (already ranked) matches."""
    gt, ok = ground_truth_at(grd_xy, field_xy, valid, pano_wh)
    err = np.linalg.norm(sat_xy - gt, axis=1)
    return {"valid": int(ok.sum()), **{t: int((ok & (err <= t)).sum()) for t in thresholds}}


def cvfm_scores(pairs: dict, predictions: dict, n_matches: int) -> MatchScore:
    """Scores over every pair of the benchmark.

    ``pairs``: key -> (field_xy (h, w, 2), valid (h, w), (W, H) of the stored panorama).
    ``predictions``: key -> (grd_xy (M, 2), sat_xy (M, 2)) sorted by rank (best first).
    """
    totals = {"valid": 0, **{t: 0 for t in THRESHOLDS_PX}}
    for key, (field_xy, valid, pano_wh) in pairs.items():
        if key not in predictions:
            continue
        grd, sat = predictions[key]
        counts = pair_counts(grd[:n_matches], sat[:n_matches], field_xy, valid, pano_wh)
        for k, v in counts.items():
            totals[k] += v
    denominator = max(n_matches * len(pairs), 1)
    pct = {t: 100.0 * totals[t] / denominator for t in THRESHOLDS_PX}
    return MatchScore(n_matches, pct[5], pct[10], pct[15], totals["valid"] / denominator, len(pairs))


def dense_scores(pairs: dict, fields: dict) -> MatchScore:
    """Dense mode: a predicted satellite point per depth pixel (NaN where none), as a precision over
    the predicted correspondences, Valid, and the recall at 15 px over valid ground-truth pixels."""
    correct = {t: 0 for t in THRESHOLDS_PX}
    gt_valid = predicted = predicted_valid = 0
    for key, (field_xy, valid, _) in pairs.items():
        pred = fields.get(key)
        gt_valid += int(valid.sum())
        if pred is None:
            continue
        if pred.shape != field_xy.shape:
            raise UserError(f"dense prediction of {key}: shape {pred.shape}, the pair's depth grid is "
                             f"{field_xy.shape}")
        has = np.isfinite(pred).all(-1)
        predicted += int(has.sum())
        predicted_valid += int((has & valid).sum())
        err = np.linalg.norm(np.where(has[..., None], pred, np.inf) - field_xy, axis=-1)
        for t in THRESHOLDS_PX:
            correct[t] += int((valid & has & (err <= t)).sum())
    pct = {t: 100.0 * correct[t] / max(predicted, 1) for t in THRESHOLDS_PX}
    return MatchScore(-1, pct[5], pct[10], pct[15], predicted_valid / max(predicted, 1), len(pairs),
                      recall_15px=100.0 * correct[15] / max(gt_valid, 1), predictions=predicted)
