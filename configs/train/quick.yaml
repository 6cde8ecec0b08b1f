# What learns on a CPU in minutes (tests/test_learning.py, quick experiments): the tiny model with one
# encoder layer, the weighted surface, no SimRefiner (3x faster steps) and the matching loss only.
# On a 200-panorama synthetic world with tiny random DINOv2 tokens: 10.41 m mean error on held-out
# panoramas against 14.06 m for the crop centre after 1200 steps (2.5 min on 2 cores).
extends: train/tiny
model:
  layers: 1
  surface: weighted
  refiner: false
train:
  lr: 1.0e-3
  vce_weight: 0.0          # VCE through the soft Procrustes slows the matching loss at this scale
  use_height_loss: false
  epochs: 1000
  max_steps: 1200
stream:
  val_split: none
