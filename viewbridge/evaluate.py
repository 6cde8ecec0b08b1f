"""Localization evaluation: metres and degrees per sample, summaries in the paper's layout."""

from __future__ import annotations

import numpy as np
import torch

from viewbridge import geometry
from viewbridge.batch import batch_to
from viewbridge.model.viewbridge import predicted_camera


@torch.no_grad()
def evaluate_loader(model, loader, device: str, use_ransac: bool = False, seed: int = 0,
                    known_orientation: bool = False) -> list[dict]:
    """Per-sample errors: metres between predicted and true camera, yaw error in [0, 180] deg.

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
        for i, key in enumerate(batch["key"]):
            if bool(batch["is_pad"][i]):
                continue
            records.append({
                "key": key, "city": batch["city"][i], "solver": solver,
                "loc_err_m": float((cam_hat[i] - cam[i]).norm()),
                "yaw_err_deg": float(geometry.angular_error_deg(float(yaw_hat[i]), float(yaw[i]))),
                "centre_err_m": float(cam[i].norm()),
                "pred_east": float(cam_hat[i, 0]), "pred_north": float(cam_hat[i, 1]),
                "true_east": float(cam[i, 0]), "true_north": float(cam[i, 1]),
                "pred_yaw": float(yaw_hat[i]), "true_yaw": float(yaw[i]),
            })
    return records


def summarize(records: list[dict]) -> dict:
    loc = np.array([r["loc_err_m"] for r in records])
    ori = np.array([r["yaw_err_deg"] for r in records])
    centre = np.array([r["centre_err_m"] for r in records])
    return {"n": len(records), "loc_mean_m": float(loc.mean()), "loc_median_m": float(np.median(loc)),
            "solver": records[0]["solver"] if records else "",
            "ori_mean_deg": float(ori.mean()), "ori_median_deg": float(np.median(ori)),
            "centre_mean_m": float(centre.mean())}
