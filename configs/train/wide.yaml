# The CPU recipe that reaches half of the crop-centre error on held-out panoramas
# (tests/test_learning.py): the quick config, twice as wide, with satellite grid jitter, and 1800 steps
# with a cosine decay. On a 500-panorama synthetic world (379 train / 100 test panoramas, tiny random
# DINOv2 tokens), `pipeline evaluate --ransac` gives 0.39-0.44 of the crop-centre error (0.62 without
# RANSAC) after 5.5 minutes of training on 2 cores (BENCHMARKS.md).
extends: train/quick
model:
  d_model: 64
  heads: 4
  points: 4
  desc_dim: 64
train:
  sat_jitter_m: 10.0
  max_steps: 1800
  lr_schedule: cosine      # at a constant lr the same figures took 2400 steps
  warmup_steps: 50
