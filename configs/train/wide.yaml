# The smallest configuration measured to reach half of the crop-centre error on held-out panoramas on a
# CPU: the quick config, twice as wide, with satellite grid jitter and 4800 steps. On an 800-panorama
# synthetic world with tiny random DINOv2 tokens, evaluated with `pipeline evaluate --ransac`: 0.455 of
# the crop centre (0.555 without RANSAC) after 11 minutes of training on 2 cores (BENCHMARKS.md).
extends: train/quick
model:
  d_model: 64
  heads: 4
  points: 4
  desc_dim: 64
train:
  sat_jitter_m: 10.0
  max_steps: 4800
