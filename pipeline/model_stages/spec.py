"""What a model stage is: one description that the job, the manifest, the dry run and the stream read."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class StreamField:
    """How one of a stage's members reaches a batch: the stream decodes ``member``, the collate stacks
    it as ``dtype`` (int8 plus a ``<field>_scale`` batch field when stored quantised with a
    ``<field>.scale.npy`` member; ``viewbridge.batch`` dequantises on the device), and the trainer
    streams it whenever the dataset has it (``train``)."""

    member: str  # the tar member extension, e.g. grd_dino.npy
    dtype: str  # the batch tensor's dtype (numpy name)
    train: bool = True  # the trainer streams it when the dataset has it
    online_input: str | None = None  # the image field an online backbone computes it from instead


@dataclass(frozen=True)
class ModelStage:
    """A model stage of `prepare`: it reads the stored images of a shard and writes its own tar set
    (``shards/<name>/<group>/<shard>.tar``) of members aligned by key."""

    name: str  # the stage's name, its config section and its tar folder
    weights_flag: str  # the CLI option that names its weights folder (e.g. --dinov2)
    check_weights: Callable[[str], dict]  # a weights folder -> its config; ModelError when unusable
    run: Callable  # (samples [(key, decoded)], section, device, dtype) -> ({key: {member: array} | None}, stats)
    describe: Callable[[dict, dict, list[dict]], dict]  # (section, common entry, markers) -> manifest `fields`
    stream_fields: dict[str, StreamField]  # stream field -> how it is read and batched
    stored_bytes: Callable[[dict], tuple[int, str]]  # config -> (tar bytes per sample, what set the size)
    time_forward: Callable[[dict], float]  # config -> seconds of one sample's forward pass on this CPU
    # (manifest `fields` entry, the stage's config section) -> the model in one line, as a reader compares
    # runs by (the report's stage table)
    identity: Callable[[dict, dict], str] = lambda spec, section: "-"
