"""What a shard was made from, as a hash: the images stage's config, and each model stage's.

A folder resumes a shard only when its marker's hash is this run's, so a changed setting never
silently keeps an older output. Model-stage sections and run-time keys (``RUNTIME_KEYS``) are left
out of the images hash: adding or recomputing a model stage, or changing the error budget or the
device, keeps the images."""

from __future__ import annotations

import copy
import hashlib
import json

from pipeline.model_stages import stage_names

RUNTIME_KEYS = ("max_error_rate", "models")


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def config_hash(config: dict) -> str:
    """sha256 of what changes the images stage's bytes (model stages and run-time keys excluded)."""
    relevant = copy.deepcopy(config)
    for key in (*stage_names(), *RUNTIME_KEYS):
        relevant.pop(key, None)
    return _sha(relevant)


def stage_hash(config: dict, stage: str, weights_sha256: str) -> str:
    """sha256 of what changes a model stage's bytes: the images it reads, its section, its weights."""
    section = {k: v for k, v in config[stage].items() if k != "weights"}
    return _sha({"images": config_hash(config), stage: section, "weights": weights_sha256})
