"""Training learns: a small configuration, trained on CPU through the real stream, localizes
held-out panoramas better than predicting the crop centre.

Measured here: 10.41 m against 14.06 m for the crop centre (0.74) after 1200 steps (2.5 min on
2 cores). The issue asks for below half of the crop centre; that is not reached yet (issue notes).
"""

from pathlib import Path

import pytest
import torch

from pipeline.jobs import prepare
from pipeline.sources.vigor import read_vigor
from pipeline.synth.vigor_layout import write_vigor_world
from pipeline.training import run_evaluate, run_train, train_config
from tests.conftest import model_config

pytestmark = pytest.mark.slow
QUICK = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "quick.yaml")
WORLD = ("pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3", "shard_size=16",
         "dinov2.pano_input=[252,504]", "dinov2.sat_input=[252,252]")


@pytest.fixture(scope="module")
def featured_world(tiny_models, tmp_path_factory):
    root, out = tmp_path_factory.mktemp("learn_world"), tmp_path_factory.mktemp("learn_ds")
    write_vigor_world(root, panoramas=200, seed=0, workers=2)
    config = model_config(tiny_models, *WORLD)
    source = read_vigor(str(root), config["labels"], config["semi_positives"], config["val_fraction"],
                        config["split_seed"])
    prepare(source, config, out, workers=2, progress=False, stages=("images", "dinov2"))
    return out


def test_quick_config_beats_the_crop_centre_on_held_out_panoramas(featured_world, tmp_path):
    torch.set_num_threads(2)
    manifest = str(featured_world / "manifest.json")
    cfg = train_config(QUICK, ())
    run_train(manifest, "same_area/train", cfg, tmp_path, log=lambda *_: None)
    summary, _ = run_evaluate(manifest, "same_area/test", str(tmp_path / "last.pt"), "known", False, cfg, None)
    assert summary["n"] >= 90
    assert summary["loc_mean_m"] < 0.85 * summary["centre_mean_m"], summary
