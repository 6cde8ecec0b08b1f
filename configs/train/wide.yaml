# The CPU recipe that reaches half of the crop-centre error on held-out panoramas
# (tests/test_learning.py): the quick config, twice as wide, with satellite grid jitter, 1200 steps.
# On a 500-panorama synthetic world (379 train / 100 test panoramas, tiny random DINOv2 tokens),
# `pipeline evaluate --ransac` gives 0.39-0.46 of the crop-centre error (0.61-0.65 without RANSAC)
# over training seeds 0-3, after 3.5 minutes of training on 2 cores (BENCHMARKS.md).
extends: train/quick
model:
  d_model: 64
  heads: 4
  points: 4
  desc_dim: 64
train:
  sat_jitter_m: 10.0
  max_steps: 1200
  lr_schedule: cosine      # the last weights come from a small lr; a constant lr scored the same (seeds 0, 2)
  warmup_steps: 50
