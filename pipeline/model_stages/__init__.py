"""Model stages of `prepare`: one module per stage, each describing itself with a ModelStage.

To add one (another backbone, rotated features, ...): write ``pipeline/model_stages/<name>.py`` with a
``STAGE = ModelStage(...)`` and list it in ``STAGES`` below, then add its config section to
``configs/vigor.yaml``. The job (`jobs.py`), the manifest, the dry run and the stream read the
description; an unknown stage name fails loudly.
"""

from __future__ import annotations

from pipeline.model_stages import dinov2, height
from pipeline.model_stages.spec import ModelStage
from viewbridge.errors import UserError

STAGES: dict[str, ModelStage] = {s.name: s for s in (dinov2.STAGE, height.STAGE)}


def model_stage(name: str) -> ModelStage:
    """The stage called ``name``; a UserError naming the known stages otherwise."""
    if name not in STAGES:
        raise UserError(f"unknown stage {name!r}; known: images, {', '.join(STAGES)}")
    return STAGES[name]


def stream_members() -> dict[str, tuple[str, ...]]:
    """Stream field -> the member extensions that can hold it, over every model stage."""
    return {field: (ext,) for stage in STAGES.values() for field, ext in stage.stream_fields.items()}
