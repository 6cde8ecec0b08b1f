"""The Dask task of a model stage: one shard of stored images in, that stage's tar and marker out.

A task reads its shard of the images stage (the stored panorama and crop, exactly what a trainer
would decode), runs the stage's model in batches (loaded once per worker), and writes
``shards/<stage>/<group>/<shard>.tar`` and its commit marker. A sample whose output is not finite
is left out of that stage's tar and listed in the marker's ``missing_keys``.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from pipeline import models
from pipeline.config import config_hash
from pipeline.members import decode_member, encode_member
from pipeline.shards import iter_samples, write_json_atomic, write_tar


def configure_torch(config: dict, workers: int) -> tuple[str, str]:
    """Threads per worker and the device for this process."""
    threads = config["models"]["torch_threads"]
    if threads == "auto":
        threads = max(1, (os.cpu_count() or 1) // max(workers, 1))
    torch.set_num_threads(int(threads))
    return models.pick_device(config["models"]["device"])


def batches(items: list, size: int):
    for i in range(0, len(items), size):
        yield items[i:i + size]


def read_stored_images(path: Path) -> list[tuple[str, dict]]:
    """(key, {json, pano.jpg, sat}) of every sample of an images-stage shard, decoded as stored."""
    samples = []
    with open(path, "rb") as f:
        for key, members in iter_samples(f):
            decoded = {"json": decode_member("json", members["json"]),
                       "pano.jpg": decode_member("pano.jpg", members["pano.jpg"])}
            sat_ext = next(e for e in members if e.startswith("sat."))
            decoded["sat"] = decode_member(sat_ext, members[sat_ext])
            samples.append((key, decoded))
    return samples


def build_model_shard(name: str, group: str, stage: str, config: dict, out: str, facts: dict,
                      workers: int) -> dict:
    """The Dask task of one model stage for one shard; returns its commit marker, which records
    the stage's ``facts`` (``jobs.stage_plan``)."""
    from pipeline.model_stages import model_stage

    out_dir = Path(out)
    images_url = f"shards/images/{group}/{name}.tar"
    device, dtype = configure_torch(config, workers)
    samples = read_stored_images(out_dir / images_url)
    results, stats = model_stage(stage).run(samples, config[stage], device, dtype)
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
            data = encode_member(ext, array)
            members.append((f"{key}.{ext}", data))
            sizes[ext] = sizes.get(ext, 0) + len(data)
    url = f"shards/{stage}/{group}/{name}.tar"
    size, sha = write_tar(out_dir / url, members) if members else (0, None)
    marker = {"shard": url if members else None, "name": name, "group": group, "stage": stage,
              "nsamples": len(samples) - len(missing), "bytes": size, "sha256": sha,
              "config_hash": facts["hash"], "images_hash": config_hash(config), "missing_keys": missing,
              "quarantine": quarantine, "bytes_by_member": sizes, "stats": stats, "device": device,
              **{k: facts[k] for k in ("section", "weights", "weights_sha256", "model_config", "images_sha256")}}
    write_json_atomic(out_dir / "_commits" / stage / f"{name}.json", marker)
    return marker
