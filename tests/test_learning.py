"""Training learns: a small configuration, trained on CPU through the real stream, localizes
held-out panoramas well below half of the error of predicting the crop centre.

`configs/train/wide.yaml` on a 500-panorama world (379 train / 100 held-out panoramas, rendered at
half VIGOR's panorama size), 2400 steps: 0.36 of the crop-centre error with RANSAC and 0.57 without on
this world (seed 0); 0.42 / 0.67 and 0.28 / 0.50 on world seeds 1 and 2 (BENCHMARKS.md,
`bench/learning_seeds.py`). About 6 minutes on 2 cores, 4 of them the training steps (the
`wide_model` fixture, which the CVFM matching tests score too).
"""

import pytest

from pipeline.commands.training import run_evaluate, train_config
from tests.conftest import WIDE

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("learning")]  # one worker builds the wide model


def test_wide_config_halves_the_crop_centre_error_on_held_out_panoramas(learning_dataset, wide_model):
    manifest = str(learning_dataset / "manifest.json")
    cfg = train_config(WIDE, ())
    plain, _ = run_evaluate(manifest, "same_area/test", str(wide_model), "known", False, cfg, None)
    ransac, _ = run_evaluate(manifest, "same_area/test", str(wide_model), "known", True, cfg, None)
    assert plain["n"] == ransac["n"] == 100
    assert ransac["loc_mean_m"] < 0.45 * ransac["centre_mean_m"], ransac  # 0.36 measured
    assert plain["loc_mean_m"] < 0.65 * plain["centre_mean_m"], plain  # 0.57 measured
