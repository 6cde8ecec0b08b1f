# The CPU recipe that reaches well below half of the crop-centre error on held-out panoramas
# (tests/test_learning.py): the quick config, twice as wide, with satellite grid jitter, FG2's InfoNCE
# anchors (inherited), 2400 steps. On 500-panorama synthetic worlds (379 train / 100 test panoramas,
# tiny random DINOv2 tokens), `pipeline evaluate --ransac` gives 0.36 / 0.42 / 0.28 of the crop-centre
# error on world seeds 0 / 1 / 2 (0.57 / 0.67 / 0.50 without RANSAC), after about 4 minutes of training
# on 2 cores; 1200 steps gave 0.42 / 0.51 / 0.36 (BENCHMARKS.md, bench/learning_seeds.py).
extends: train/quick
model:
  d_model: 64
  heads: 4
  points: 4
  desc_dim: 64
train:
  sat_jitter_m: 10.0
  max_steps: 2400
  lr_schedule: cosine      # the last weights come from a small lr; a constant lr scored the same (seeds 0, 2)
  warmup_steps: 50
