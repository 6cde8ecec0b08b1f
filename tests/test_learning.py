"""Training learns: a small configuration, trained on CPU through the real stream, localizes
held-out panoramas well below half of the error of predicting the crop centre.

`configs/train/wide.yaml` on a 500-panorama world (379 train / 100 held-out panoramas, rendered at
half VIGOR's panorama size), 2400 steps: 0.36 of the crop-centre error with RANSAC and 0.57 without on
this world (seed 0); 0.42 / 0.67 and 0.28 / 0.50 on world seeds 1 and 2 (BENCHMARKS.md,
`bench/learning_seeds.py`). About 6 minutes on 2 cores, 4 of them the training steps.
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
WIDE = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "wide.yaml")
WORLD = ("pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3", "shard_size=16",
         "dinov2.pano_input=[252,504]", "dinov2.sat_input=[252,252]", "val_fraction=0.05",
         "source_sizes.pano=[512,1024]")


@pytest.fixture(scope="module")
def featured_world(tiny_models, tmp_path_factory):
    root, out = tmp_path_factory.mktemp("learn_world"), tmp_path_factory.mktemp("learn_ds")
    write_vigor_world(root, panoramas=500, seed=0, workers=2, test_fraction=0.2, pano_size=(512, 1024))
    config = model_config(tiny_models, *WORLD)
    source = read_vigor(str(root), config["labels"], config["semi_positives"], config["val_fraction"],
                        config["split_seed"])
    prepare(source, config, out, workers=2, progress=False, stages=("images", "dinov2"))
    return out


@pytest.mark.timeout(1200)  # world, training and evaluation: about 360 s here (the suite: 600 s)
def test_wide_config_halves_the_crop_centre_error_on_held_out_panoramas(featured_world, tmp_path):
    torch.set_num_threads(2)
    manifest = str(featured_world / "manifest.json")
    cfg = train_config(WIDE, ())
    run_train(manifest, "same_area/train", cfg, tmp_path, log=lambda *_: None)
    checkpoint = str(tmp_path / "last.pt")
    plain, _ = run_evaluate(manifest, "same_area/test", checkpoint, "known", False, cfg, None)
    ransac, _ = run_evaluate(manifest, "same_area/test", checkpoint, "known", True, cfg, None)
    assert plain["n"] == ransac["n"] == 100
    assert ransac["loc_mean_m"] < 0.45 * ransac["centre_mean_m"], ransac  # 0.36 measured
    assert plain["loc_mean_m"] < 0.65 * plain["centre_mean_m"], plain  # 0.57 measured
