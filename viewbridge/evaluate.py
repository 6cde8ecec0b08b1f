"""Localization evaluation: metres and degrees per sample, summaries in the paper's layout."""

from __future__ import annotations

import numpy as np
import torch

from viewbridge import geometry
from viewbridge.batch import batch_to
from viewbridge.model.viewbridge import predicted_camera


def localization_errors(r_hat: torch.Tensor, t_hat: torch.Tensor, r: torch.Tensor, t: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """(ours, FG2's) localization error per sample, metres, for poses q = R p + t.

    Ours is the camera's distance, |c_hat - c| with c = -R^T t. FG2's evaluation (``vigor_eval.py``)
    reports the translation's distance, |t_hat - t|. They agree when R_hat = R (a given heading) and
    differ by the rotation error's effect on t otherwise: |t_hat - t| = |R_hat c_hat - R c|."""
    cam_hat, _ = predicted_camera(r_hat, t_hat)
    cam, _ = predicted_camera(r, t)
    return (cam_hat - cam).norm(dim=-1), (t_hat - t).norm(dim=-1)


@torch.no_grad()
def evaluate_loader(model, loader, device: str, use_ransac: bool = False, seed: int = 0,
                    known_orientation: bool = False) -> list[dict]:
    """Per-sample errors: metres between predicted and true camera (ours) and between the predicted and
    true translation (FG2's, :func:`localization_errors`), yaw error in [0, 180] deg.

    ``known_orientation``: the batch's true heading goes to the model, whose ``known_yaw`` setting
    decides whether the solver uses it (given: translation only) or solves the full pose (solve)."""
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    records = []
    solver = "given" if known_orientation and model.cfg.known_yaw == "given" else "solve"
    for batch in loader:
        tensors = {k: v for k, v in batch_to(batch, device).items() if torch.is_tensor(v)}
        out = model(tensors["grd_dino"], tensors["sat_dino"], tensors["gsd"], tensors["sat_size"],
                    use_ransac=use_ransac, generator=generator,
                    known_yaw=tensors["yaw"] if known_orientation else None)
        cam_hat, yaw_hat = predicted_camera(out["R"].float(), out["t"].float())
        cam, yaw = predicted_camera(tensors["R"].float(), tensors["t"].float())
        ours, fg2 = localization_errors(out["R"].float(), out["t"].float(), tensors["R"].float(), tensors["t"].float())
        for i, key in enumerate(batch["key"]):
            if bool(batch["is_pad"][i]):
                continue
            records.append({
                "key": key, "city": batch["city"][i], "solver": solver,
                "loc_err_m": float(ours[i]), "loc_fg2_err_m": float(fg2[i]),
                "yaw_err_deg": float(geometry.angular_error_deg(float(yaw_hat[i]), float(yaw[i]))),
                "centre_err_m": float(cam[i].norm()),
                "pred_east": float(cam_hat[i, 0]), "pred_north": float(cam_hat[i, 1]),
                "true_east": float(cam[i, 0]), "true_north": float(cam[i, 1]),
                "pred_yaw": float(yaw_hat[i]), "true_yaw": float(yaw[i]),
            })
    return records


def summarize(records: list[dict]) -> dict:
    loc = np.array([r["loc_err_m"] for r in records])
    fg2 = np.array([r["loc_fg2_err_m"] for r in records])
    ori = np.array([r["yaw_err_deg"] for r in records])
    centre = np.array([r["centre_err_m"] for r in records])
    return {"n": len(records), "loc_mean_m": float(loc.mean()), "loc_median_m": float(np.median(loc)),
            "loc_fg2_mean_m": float(fg2.mean()), "loc_fg2_median_m": float(np.median(fg2)),
            "solver": records[0]["solver"] if records else "",
            "ori_mean_deg": float(ori.mean()), "ori_median_deg": float(np.median(ori)),
            "centre_mean_m": float(centre.mean())}
