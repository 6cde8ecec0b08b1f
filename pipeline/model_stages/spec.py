"""What a model stage is: one description that the job, the manifest, the dry run and the stream read."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ModelStage:
    """A model stage of `prepare`: it reads the stored images of a shard and writes its own tar set
    (``shards/<name>/<group>/<shard>.tar``) of members aligned by key."""

    name: str  # the stage's name, its config section and its tar folder
    weights_flag: str  # the CLI option that names its weights folder (e.g. --dinov2)
    check_weights: Callable[[str], dict]  # a weights folder -> its config; ModelError when unusable
    run: Callable  # (samples [(key, decoded)], section, device, dtype) -> ({key: {member: array} | None}, stats)
    describe: Callable[[dict, dict, list[dict]], dict]  # (section, common entry, markers) -> manifest `fields`
    stream_fields: dict[str, str]  # stream field -> the tar member extension it reads
    stored_bytes: Callable[[dict], tuple[int, str]]  # config -> (tar bytes per sample, what set the size)
    time_forward: Callable[[dict], float]  # config -> seconds of one sample's forward pass on this CPU
