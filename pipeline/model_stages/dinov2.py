"""The `dinov2` stage: DINOv2 last-layer patch tokens of the stored panorama and satellite crop."""

from __future__ import annotations

import time

import numpy as np
import torch

from pipeline.model_stages import models
from pipeline.model_stages.spec import ModelStage, StreamField
from pipeline.stages import features
from pipeline.storage.shards import npy_file_bytes, tar_bytes

VIEWS = (("grd_dino", "pano.jpg", "pano_input", "panorama"), ("sat_dino", "sat", "sat_input", "satellite crop"))


def run(samples: list[tuple[str, dict]], cfg: dict, device: str, dtype: str):
    """({key: {member: array} or None when not finite}, fidelity sums) for decoded samples."""
    from pipeline.model_stages.task import batches

    model = models.load_dinov2(cfg["weights"], device, dtype)
    out, fidelity = {}, {"cos_sum": 0.0, "cos_min": 1.0, "tokens": 0}
    for chunk in batches(samples, int(cfg["batch_size"])):
        views = {}
        for member, image_key, size_key, _ in VIEWS:
            pixels = features.to_model_input([s[image_key] for _, s in chunk], tuple(cfg[size_key]), cfg["normalize"])
            views[member] = features.patch_tokens(model, pixels, device, dtype)
        for i, (key, _) in enumerate(chunk):
            tokens = {member: v[i] for member, v in views.items()}
            if not all(np.isfinite(t).all() for t in tokens.values()):
                out[key] = None
                continue
            arrays = {}
            for member, t in tokens.items():
                stored = features.encode_tokens(t, cfg["dtype"])
                cos = features.cosine(features.decode_tokens(stored[""], stored.get(".scale")), t)
                fidelity["cos_sum"] += float(cos.sum())
                fidelity["cos_min"] = min(fidelity["cos_min"], float(cos.min()))
                fidelity["tokens"] += int(cos.size)
                arrays.update({f"{member}{suffix}.npy": a for suffix, a in stored.items()})
            out[key] = arrays
    return out, fidelity


def describe(cfg: dict, common: dict, markers: list[dict]) -> dict:
    """The stage's manifest `fields` entries, with the measured fidelity of its storage dtype."""
    tokens = sum(m["stats"].get("tokens", 0) for m in markers)
    cos_sum = sum(m["stats"].get("cos_sum", 0) for m in markers)
    fidelity = {"mean_cosine_to_fp32": cos_sum / max(tokens, 1),
                "min_cosine_to_fp32": min((m["stats"].get("cos_min", 1.0) for m in markers), default=1.0)}
    channels = int(markers[0]["model_config"]["hidden_size"])
    out = {}
    for member, _, size_key, view in VIEWS:
        size = cfg[size_key]
        h, w = size[0] // features.PATCH, size[1] // features.PATCH
        out[f"{member}.npy"] = {**common, "meaning": "DINOv2 last-layer normalised patch tokens "
                                f"of the stored {view} (CLS and register tokens dropped)",
                                "dtype": cfg["dtype"], "shape": [h, w, "C"], "channels": channels,
                                "input_size": list(size), "normalize": cfg["normalize"], "fidelity": fidelity,
                                "frame": "token (i, j) covers input rows [14 i, 14 i + 14) "
                                         "and columns [14 j, 14 j + 14)"}
        if cfg["dtype"] == "int8":
            out[f"{member}.scale.npy"] = {**common, "meaning": f"per-token scale of {member}.npy: "
                                          "float = int8 * scale", "dtype": "float16", "shape": [h, w, 1]}
    return out


def stored_bytes(config: dict) -> tuple[int, str]:
    """Tar bytes per sample from the input sizes, the dtype and the backbone's width."""
    cfg = config["dinov2"]
    if cfg.get("weights"):
        channels, source = int(models.check_dinov2(cfg["weights"])["hidden_size"]), cfg["weights"]
    else:
        channels, source = 1024, "assumed ViT-L/14 (no weights folder given)"
    itemsize = 1 if cfg["dtype"] == "int8" else 2
    sizes = []
    for _, _, size_key, _ in VIEWS:
        h, w = (v // features.PATCH for v in cfg[size_key])
        sizes.append(npy_file_bytes((h, w, channels), itemsize))
        if cfg["dtype"] == "int8":
            sizes.append(npy_file_bytes((h, w, 1), 2))
    return tar_bytes(sizes), f"{channels} channels ({source})"


def time_forward(config: dict) -> float:
    cfg = config["dinov2"]
    model = models.load_dinov2(cfg["weights"], "cpu", "float32")
    start = time.perf_counter()
    with torch.inference_mode():
        for _, _, size_key, _ in VIEWS:
            model(pixel_values=torch.rand(1, 3, *cfg[size_key]))
    return time.perf_counter() - start


def identity(spec: dict, section: dict) -> str:
    """The field's model as the report shows it: width, input size, dtype."""
    size = spec.get("input_size") or ["?", "?"]
    return f"DINOv2, {spec.get('channels', '?')}-d, input {size[0]} x {size[1]}, {spec.get('dtype')}"


STAGE = ModelStage(name="dinov2", weights_flag="--dinov2", check_weights=models.check_dinov2, run=run,
                   describe=describe, stream_fields={
                       "grd_dino": StreamField("grd_dino.npy", "float16", online_input="pano"),
                       "sat_dino": StreamField("sat_dino.npy", "float16", online_input="sat")},
                   stored_bytes=stored_bytes, time_forward=time_forward, identity=identity)
