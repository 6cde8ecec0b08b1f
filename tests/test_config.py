"""Configs: `extends` merges, --set overrides parse like YAML, and mistakes are named."""

import pytest

from pipeline.config import ConfigError, load_config


def test_overrides_parse_numbers_lists_and_strings():
    cfg = load_config("train/vigor", None, ("train.lr=2e-3", "train.max_steps=12", "stream.orientation=unknown",
                                            "backbone.pano_input=[252,504]", "train.lr_schedule=cosine"))
    assert cfg["train"]["lr"] == 0.002 and isinstance(cfg["train"]["lr"], float)
    assert cfg["train"]["max_steps"] == 12
    assert cfg["stream"]["orientation"] == "unknown" and cfg["train"]["lr_schedule"] == "cosine"
    assert cfg["backbone"]["pano_input"] == [252, 504]


def test_extends_merges_over_the_parent():
    tiny = load_config("train/tiny")
    paper = load_config("train/vigor")
    assert tiny["model"]["bev_n"] == 15 and paper["model"]["bev_n"] == 41
    assert tiny["model"]["heights"] == paper["model"]["heights"]  # inherited


@pytest.mark.parametrize("item, message", [("train.lr", "expected key=value"),
                                           ("train.learning_rate=1", "unknown key 'learning_rate'"),
                                           ("train.lr.x=1", "'lr' is not a section")])
def test_bad_overrides_are_named(item, message):
    with pytest.raises(ConfigError, match=message):
        load_config("train/vigor", None, (item,))
