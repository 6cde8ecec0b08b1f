"""docs/fidelity.md names every model and training option, so "every choice is in docs/fidelity.md"
stays true when an option is added."""

from dataclasses import fields
from pathlib import Path

from viewbridge.model.config import ModelConfig
from viewbridge.train import TrainConfig

DOC = Path(__file__).resolve().parents[1] / "docs" / "fidelity.md"


def test_every_model_and_training_option_is_named_in_fidelity_md():
    text = DOC.read_text()
    options = [f"model.{f.name}" for f in fields(ModelConfig)] + [
        f"train.{f.name}" for f in fields(TrainConfig) if f.name != "model"]
    missing = [o for o in options if f"`{o}" not in text and f" {o}" not in text and f"{o}`" not in text]
    assert not missing, f"docs/fidelity.md does not name {missing}"
