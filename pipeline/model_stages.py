"""Model stages of `prepare`: DINOv2 features and pseudo-height maps, one tar set each.

A model-stage task reads its shard of the images stage (the stored panorama and crop, exactly
what a trainer would decode), runs the model in batches (loaded once per worker), and writes
``shards/<stage>/<group>/<shard>.tar`` and its commit marker. A sample whose output is not
finite is left out of that stage's tar and listed in the marker's ``missing_keys``.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from pipeline import models
from pipeline.codecs import decode_member
from pipeline.config import config_hash
from pipeline.shards import iter_samples, write_json_atomic, write_tar
from pipeline.stages import features, height

STAGE_MEMBERS = {"dinov2": ("grd_dino.npy", "sat_dino.npy"), "height": ("height.npy", "height_layer.npy")}


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def configure_torch(config: dict, workers: int) -> tuple[str, str]:
    """Threads per worker and the device for this process."""
    threads = config["models"]["torch_threads"]
    if threads == "auto":
        threads = max(1, (os.cpu_count() or 1) // max(workers, 1))
    torch.set_num_threads(int(threads))
    return models.pick_device(config["models"]["device"])


def _batches(items: list, size: int):
    for i in range(0, len(items), size):
        yield items[i:i + size]


def dinov2_outputs(samples: list[tuple[str, dict]], cfg: dict, device: str, dtype: str):
    """({key: {member: array} or None when not finite}, fidelity sums) for decoded samples."""
    model = models.load_dinov2(cfg["weights"], device, dtype)
    out, fidelity = {}, {"cos_sum": 0.0, "cos_min": 1.0, "tokens": 0}
    for chunk in _batches(samples, int(cfg["batch_size"])):
        views = {}
        for member, image_key, size in (("grd_dino", "pano.jpg", cfg["pano_input"]),
                                        ("sat_dino", "sat", cfg["sat_input"])):
            images = [s[image_key] for _, s in chunk]
            pixels = features.to_model_input(images, tuple(size), cfg["normalize"])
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


def height_outputs(samples: list[tuple[str, dict]], cfg: dict, device: str, dtype: str):
    model = models.load_depth_anything(cfg["weights"], device, dtype)
    out = {}
    for chunk in _batches(samples, int(cfg["batch_size"])):
        inv = height.inverse_depth(model, [s["sat"] for _, s in chunk], device, dtype)
        for (key, s), d in zip(chunk, inv, strict=True):
            if not np.isfinite(d).all():
                out[key] = None
                continue
            size = int(cfg["size"])
            small = cv2.resize(d, (size, size), interpolation=cv2.INTER_AREA)
            meta = s["json"]
            box = tuple(meta[f"sat_valid_{k}"] for k in ("x0", "y0", "x1", "y1"))
            h = height.inverse_depth_to_height(small, cfg["anchor_m"], cfg["scale_rule"], cfg["top_m"],
                                               cfg["metres_per_unit"], height.valid_mask(size, meta["sat_size"], box))
            bev = height.sample_at_bev(h, meta["sat_size"], meta["gsd"], int(cfg["bev_n"]),
                                       float(cfg["bev_extent_m"]))
            layers = height.layer_index(bev, int(cfg["layers"]), cfg["z_min"], cfg["z_max"])
            out[key] = {"height.npy": h.astype(np.float16), "height_layer.npy": layers}
    return out, {}


RUNNERS = {"dinov2": dinov2_outputs, "height": height_outputs}


def build_model_shard(name: str, group: str, stage: str, config: dict, out: str, shash: str,
                      workers: int) -> dict:
    """The Dask task of one model stage for one shard; returns its commit marker."""
    out_dir = Path(out)
    images_url = f"shards/images/{group}/{name}.tar"
    device, dtype = configure_torch(config, workers)
    samples = []
    with open(out_dir / images_url, "rb") as f:
        for key, members in iter_samples(f):
            decoded = {"json": decode_member("json", members["json"]),
                       "pano.jpg": decode_member("pano.jpg", members["pano.jpg"])}
            sat_ext = next(e for e in members if e.startswith("sat."))
            decoded["sat"] = decode_member(sat_ext, members[sat_ext])
            samples.append((key, decoded))
    results, stats = RUNNERS[stage](samples, config[stage], device, dtype)
    members, missing, quarantine, sizes = [], [], [], {}
    for key, _ in samples:
        arrays = results[key]
        if arrays is None:
            missing.append(key)
            quarantine.append({"key": key, "source": images_url, "reason": "non_finite_output",
                               "stage": stage,
                               "detail": f"{images_url}: {stage} produced non-finite values for {key}"})
            continue
        for ext, array in arrays.items():
            data = npy_bytes(array)
            members.append((f"{key}.{ext}", data))
            sizes[ext] = sizes.get(ext, 0) + len(data)
    url = f"shards/{stage}/{group}/{name}.tar"
    size, sha = write_tar(out_dir / url, members) if members else (0, None)
    marker = {"shard": url if members else None, "name": name, "group": group, "stage": stage,
              "nsamples": len(samples) - len(missing), "bytes": size, "sha256": sha,
              "config_hash": shash, "images_hash": config_hash(config), "missing_keys": missing,
              "quarantine": quarantine,
              "bytes_by_member": sizes, "stats": stats, "device": device}
    write_json_atomic(out_dir / "_commits" / stage / f"{name}.json", marker)
    return marker
