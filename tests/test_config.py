"""Configs: `extends` merges, --set overrides parse like YAML, and mistakes are named."""

import pytest

from pipeline.settings.config import ConfigError, load_config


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
                                           ("train.lr.x=1", "'train.lr' is a value, not a section"),
                                           ("shard_size=-1", r"shard_size = -1: expected a number >= 1"),
                                           ("shard_size=abc", r"shard_size = 'abc': expected an integer"),
                                           ("sat.gsd=nan", "sat.gsd = nan: expected a finite number"),
                                           ("sat.gsd=-0.1", "expected a number > 0"),
                                           ("sat.size=0", "sat.size = 0: expected a number >= 1"),
                                           ("val_fraction=1", r"expected a number in \[0, 1\)"),
                                           ("source_sizes.pano=[1024,.inf]", "expected a finite number"),
                                           ("semi_positives=1", "expected true or false"),
                                           ("shard_sise=5", "unknown key 'shard_sise' in the config; did you mean "
                                                            "'shard_size'"),
                                           ("pano.heigth=512", "unknown key 'heigth' in pano; did you mean 'height'"),
                                           ("pano=3", "pano is a section of the config")])
def test_bad_overrides_are_named(item, message):
    with pytest.raises(ConfigError, match=message):
        load_config("vigor" if not item.startswith("train.") else "train/vigor", None, (item,))


def test_a_config_file_is_held_to_the_same_schema(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("extends: vigor\nshard_size: 50\nsat:\n  gsd: 0.2\n")
    assert load_config("vigor", str(good))["sat"]["gsd"] == 0.2
    for text, message in (("shard_size: 50\nshard_sise: 5\n", "unknown key 'shard_sise'.*did you mean 'shard_size'"),
                          ("sat:\n  gsd: .nan\n", "sat.gsd = nan: expected a finite number"),
                          ("shard_size: -1\n", "shard_size = -1"),
                          ("pano:\n  heigth: 5\n", "did you mean 'height'")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=message) as err:
            load_config("vigor", str(bad))
        assert str(bad) in str(err.value)


def test_the_cli_refuses_a_bad_value_in_one_line_before_any_work(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    pipeline = str(Path(sys.executable).parent / "pipeline")
    run = subprocess.run([pipeline, "prepare", "--dataset", "vigor", "--root", str(tmp_path), "--out",
                          str(tmp_path / "out"), "--set", "shard_size=-1"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and run.stderr.strip().splitlines() == [
        "Error: --set shard_size=-1: shard_size = -1: expected a number >= 1"], run.stderr
    assert not (tmp_path / "out").exists()


def test_every_shipped_config_passes_the_schema():
    from pipeline.settings.config import CONFIG_DIR

    for path in sorted(CONFIG_DIR.glob("train/*.yaml")):
        assert load_config("train/vigor", str(path))["model"], path
    for dataset in ("vigor", "dressd", "cvfm"):
        assert load_config(dataset, str(CONFIG_DIR / f"{dataset}.yaml"))["dataset"] == dataset
