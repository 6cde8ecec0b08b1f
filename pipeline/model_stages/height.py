"""The `height` stage: pseudo-height maps of the satellite crop from Depth Anything V2 (paper Sec. 3.2)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch

from pipeline.model_stages import models
from pipeline.model_stages.spec import ModelStage, StreamField
from pipeline.stages import height as height_maps
from pipeline.storage.shards import npy_file_bytes, tar_bytes


def run(samples: list[tuple[str, dict]], cfg: dict, device: str, dtype: str):
    """({key: {height.npy, height_layer.npy} or None when not finite}, no stats)."""
    from pipeline.model_stages.task import batches

    model = models.load_depth_anything(cfg["weights"], device, dtype)
    out = {}
    for chunk in batches(samples, int(cfg["batch_size"])):
        inv = height_maps.inverse_depth(model, [s["sat"] for _, s in chunk], device, dtype)
        for (key, s), d in zip(chunk, inv, strict=True):
            if not np.isfinite(d).all():
                out[key] = None
                continue
            size = int(cfg["size"])
            small = cv2.resize(d, (size, size), interpolation=cv2.INTER_AREA)
            meta = s["json"]
            box = tuple(meta[f"sat_valid_{k}"] for k in ("x0", "y0", "x1", "y1"))
            h = height_maps.inverse_depth_to_height(small, cfg["anchor_m"], cfg["scale_rule"], cfg["top_m"],
                                                    cfg["metres_per_unit"],
                                                    height_maps.valid_mask(size, meta["sat_size"], box))
            bev = height_maps.sample_at_bev(h, meta["sat_size"], meta["gsd"], int(cfg["bev_n"]),
                                            float(cfg["bev_extent_m"]))
            layers = height_maps.layer_index(bev, int(cfg["layers"]), cfg["z_min"], cfg["z_max"])
            out[key] = {"height.npy": h.astype(np.float16), "height_layer.npy": layers}
    return out, {}


def describe(cfg: dict, common: dict, markers: list[dict]) -> dict:
    return {
        "height.npy": {**common, "meaning": "pseudo-height (m, ground-view camera frame) from Depth Anything "
                       "inverse depth on the satellite crop: minimum -> anchor_m, linear above "
                       f"({cfg['scale_rule']})", "dtype": "float16", "shape": [cfg["size"], cfg["size"]],
                       "anchor_m": cfg["anchor_m"], "scale_rule": cfg["scale_rule"], "top_m": cfg["top_m"],
                       "metres_per_unit": cfg["metres_per_unit"],
                       "frame": "the satellite crop's extent and centre at `size` px "
                                "(gsd * sat_size / size m/px)"},
        "height_layer.npy": {**common, "meaning": "index of the nearest BEV height layer at each BEV cell "
                             f"({cfg['layers']} layers over [{cfg['z_min']}, {cfg['z_max']}] m; "
                             f"{cfg['bev_n']} x {cfg['bev_n']} cells over {cfg['bev_extent_m']} m about the "
                             "crop centre, row 0 north)", "dtype": "uint8",
                             "shape": [cfg["bev_n"], cfg["bev_n"]]},
    }


def stored_bytes(config: dict) -> tuple[int, str]:
    cfg = config["height"]
    sizes = [npy_file_bytes((cfg["size"], cfg["size"]), 2), npy_file_bytes((cfg["bev_n"], cfg["bev_n"]), 1)]
    return tar_bytes(sizes), f"{cfg['size']} px height map"


def time_forward(config: dict) -> float:
    model = models.load_depth_anything(config["height"]["weights"], "cpu", "float32")
    h, w = height_maps.model_input_size((config["sat"]["size"],) * 2)
    start = time.perf_counter()
    with torch.inference_mode():
        model(pixel_values=torch.rand(1, 3, h, w))
    return time.perf_counter() - start


def identity(spec: dict, h: dict) -> str:
    """The field's model as the report shows it: map size, anchor, scale rule, layers."""
    return (f"Depth Anything V2, {h.get('size')} px map, ground anchored at {h.get('anchor_m')} m, "
            f"{h.get('scale_rule')} scale, {h.get('layers')} layers over [{h.get('z_min')}, {h.get('z_max')}] m")


STAGE = ModelStage(name="height", weights_flag="--depth-model", check_weights=models.check_depth_anything,
                   run=run, describe=describe,
                   stream_fields={"height": StreamField("height.npy", "float16"),
                                  "height_layer": StreamField("height_layer.npy", "int64", train=False)},
                   stored_bytes=stored_bytes, time_forward=time_forward, identity=identity)
