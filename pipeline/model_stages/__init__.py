"""Model stages of `prepare`: one module per stage, each describing itself with a ModelStage; the
registry that both the prepare job (writing) and the stream (reading) follow. Also the frozen models'
loading (``models``) and the online backbone of training (``online_backbone``).

May import: storage, settings, the prepare job's array stages and ``viewbridge``; never the job,
the stream or a command.

To add one (another backbone, rotated features, ...): write ``pipeline/model_stages/<name>.py`` with a
``STAGE = ModelStage(...)`` and list it in ``STAGES`` below, then add its config section to
``configs/vigor.yaml``. The job (`pipeline/prepare/job.py`), the manifest, the dry run, the stream's decode and
collate, and the trainer's field list read the description; an unknown stage name fails loudly, and
two stages that claim one stream field are refused when the registry is built.
"""

from __future__ import annotations

from pipeline.model_stages import dinov2, height
from pipeline.model_stages.spec import ModelStage, StreamField
from viewbridge.errors import UserError

RESERVED_FIELDS = ("pano", "sat", "meta")  # the images stage's fields


def registry(stages) -> dict[str, ModelStage]:
    """Stages by name; a UserError when two share a name or a stream field, or claim an images field."""
    out: dict[str, ModelStage] = {}
    owner = dict.fromkeys(RESERVED_FIELDS, "images")
    for stage in stages:
        if stage.name in out or stage.name == "images":
            raise UserError(f"model stage {stage.name!r} is registered twice")
        for field in stage.stream_fields:
            if field in owner:
                raise UserError(f"model stages {owner[field]!r} and {stage.name!r} both claim the stream field "
                                f"{field!r}; a field has one writer")
            owner[field] = stage.name
        out[stage.name] = stage
    return out


STAGES: dict[str, ModelStage] = registry((dinov2.STAGE, height.STAGE))


def stage_names() -> list[str]:
    """The registered model stages, in registry order (read at call time)."""
    return list(STAGES)


def model_stage(name: str) -> ModelStage:
    """The stage called ``name``; a UserError naming the known stages otherwise."""
    if name not in STAGES:
        raise UserError(f"unknown stage {name!r}; known: images, {', '.join(STAGES)}")
    return STAGES[name]


def stream_fields() -> dict[str, StreamField]:
    """Every model stage's stream fields, by name."""
    return {field: spec for stage in STAGES.values() for field, spec in stage.stream_fields.items()}
