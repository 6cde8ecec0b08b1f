"""The Dask task of a model stage: one shard of stored images in, that stage's tar parts and marker out.

A task reads its shard of the images stage (the stored panorama and crop, exactly what a trainer
would decode), runs the stage's model in batches (loaded once per worker), and writes
``shards/<stage>/<group>/<shard>.tar`` (more parts, ``<shard>-p001.tar`` ..., when the stage's bytes
pass ``shard_bytes``) and its commit marker. A sample whose output is not finite is left out of that
stage's tars and listed in the marker's ``missing_keys``.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from pathlib import Path

import torch

from pipeline.model_stages import models
from pipeline.storage.commits import commit, shard_path
from pipeline.storage.members import decode_member, encode_member
from pipeline.storage.shards import PartWriter, iter_samples, tar_bytes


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


def read_stored_images(paths: list[Path]) -> Iterator[tuple[str, dict]]:
    """(key, {json, pano.jpg, sat}) of every sample of an images-stage shard's parts, decoded as
    stored, one sample at a time."""
    for path in paths:
        with open(path, "rb") as f:
            for key, members in iter_samples(f):
                decoded = {"json": decode_member("json", members["json"]),
                           "pano.jpg": decode_member("pano.jpg", members["pano.jpg"])}
                sat_ext = next(e for e in members if e.startswith("sat."))
                decoded["sat"] = decode_member(sat_ext, members[sat_ext])
                yield key, decoded


def merge_stats(total: dict, part: dict) -> dict:
    """Stage statistics of two runs combined: ``*_min`` by min, ``*_max`` by max, the rest summed."""
    out = dict(total)
    for k, v in part.items():
        if k not in out:
            out[k] = v
        else:
            out[k] = min(out[k], v) if k.endswith("_min") else max(out[k], v) if k.endswith("_max") else out[k] + v
    return out


def build_model_shard(name: str, group: str, stage: str, config: dict, out: str, facts: dict,
                      workers: int) -> dict:
    """The Dask task of one model stage for one shard; returns its commit marker, which records
    the stage's ``facts`` (``pipeline.prepare.job.stage_plan``). The images are read, run and written in chunks of
    one output part (``shard_bytes``): memory holds one part, not the shard."""
    from pipeline.model_stages import model_stage

    spec = model_stage(stage)
    out_dir = Path(out)
    device, dtype = configure_torch(config, workers)
    cap = int(config["shard_bytes"])
    writer = PartWriter(out_dir, shard_path(stage, group, name), cap)
    per_part = max(1, cap // max(spec.stored_bytes(config)[0], 1))
    missing, quarantine, sizes, stats, seen = [], [], {}, {}, 0
    samples = read_stored_images([out_dir / url for url in facts["images_parts"]])
    while chunk := list(itertools.islice(samples, per_part)):
        seen += len(chunk)
        results, chunk_stats = spec.run(chunk, config[stage], device, dtype)
        stats = merge_stats(stats, chunk_stats)
        for key, _ in chunk:
            arrays = results[key]
            if arrays is None:
                missing.append(key)
                where = facts["images_parts"][0]
                quarantine.append({"key": key, "source": where, "reason": "non_finite_output", "stage": stage,
                                   "detail": f"{where}: {stage} produced non-finite values for {key}"})
                continue
            members = [(f"{key}.{ext}", encode_member(ext, array)) for ext, array in arrays.items()]
            for member, data in members:
                ext = member.split(".", 1)[1]
                sizes[ext] = sizes.get(ext, 0) + len(data)
            writer.place(tar_bytes([len(d) for _, d in members]))
            writer.add(members)
    return commit(out_dir, stage, name, group, seen - len(missing), facts["hash"], {
        "images_hash": facts["images_hash"], "missing_keys": missing, "quarantine": quarantine,
        "bytes_by_member": sizes, "stats": stats, "device": device,
        **{k: facts[k] for k in ("section", "weights", "weights_sha256", "model_config", "images_sha256")}},
        writer.close())
