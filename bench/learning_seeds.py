"""The learning test's recipe on synthetic worlds of several seeds: held-out error over the
crop-centre error, with and without RANSAC (tests/test_learning.py runs world seed 0).

    .venv/bin/python bench/learning_seeds.py --work /tmp/learn --world-seeds 0 1 2 \
        [--config configs/train/wide.yaml] [--set train.seed=1 ...]

Each world is built and prepared once under --work (as the test's fixture does) and reused by
later runs; each run trains in a fresh folder and prints one row per world.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from pipeline.commands.training import run_evaluate, run_train, train_config
from pipeline.model_stages.models import make_tiny_models
from pipeline.prepare.job import prepare
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config
from pipeline.synth.vigor_layout import write_vigor_world

ROOT = Path(__file__).resolve().parents[1]
WORLD = ("shard_size=16", "pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3",
         "dinov2.pano_input=[252,504]", "dinov2.sat_input=[252,252]", "val_fraction=0.05",
         "source_sizes.pano=[512,1024]", "dinov2.batch_size=4")


def featured_world(work: Path, seed: int) -> Path:
    """The test's 500-panorama world of ``seed``, prepared with images and tiny DINOv2 tokens."""
    out = work / f"ds_{seed}"
    if (out / "manifest.json").is_file():
        return out
    if not (work / "models" / "dinov2").is_dir():
        make_tiny_models(work / "models")
    root = work / f"world_{seed}"
    write_vigor_world(root, panoramas=500, seed=seed, workers=2, test_fraction=0.2, pano_size=(512, 1024))
    config = load_config("vigor", overrides=WORLD)
    config["dinov2"]["weights"] = str(work / "models" / "dinov2")
    source = read_vigor(str(root), config["labels"], config["semi_positives"], config["val_fraction"],
                        config["split_seed"])
    prepare(source, config, out, workers=2, progress=False, stages=("images", "dinov2"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--world-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--config", default=str(ROOT / "configs" / "train" / "wide.yaml"))
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    cfg = train_config(args.config, tuple(args.overrides))
    for seed in args.world_seeds:
        data = featured_world(args.work, seed)
        run = args.work / f"run_{seed}_{int(time.time())}"
        start = time.perf_counter()
        run_train(str(data / "manifest.json"), "same_area/train", cfg, run, log=lambda *_: None)
        seconds = time.perf_counter() - start
        rows = [run_evaluate(str(data / "manifest.json"), "same_area/test", str(run / "last.pt"), "known",
                             ransac, cfg, None)[0] for ransac in (False, True)]
        print(json.dumps({"world_seed": seed, "overrides": args.overrides, "train_s": round(seconds),
                          "plain": round(rows[0]["loc_mean_m"] / rows[0]["centre_mean_m"], 3),
                          "ransac": round(rows[1]["loc_mean_m"] / rows[1]["centre_mean_m"], 3),
                          "n": rows[0]["n"]}), flush=True)


if __name__ == "__main__":
    main()
