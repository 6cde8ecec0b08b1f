# A small configuration that trains in minutes on a CPU (tests, demos).
extends: train/vigor
model:
  bev_n: 15
  layers: 2
  d_model: 32
  ffn_dim: 0               # twice d_model
  # The CPU recipes' encoder (tests/test_learning.py's figures were measured with it): narrow queries need
  # the tokens projected to their width, and at this scale these settings learned in the steps we have.
  activation: gelu
  token_input: projected
  query_pos: learned
  query_init: normal
  height_offsets: per_height
  attn_dropout: 0.0
  head: mlp                # small MLP heads: the paper config's FG2 heads are 11 M parameters
  heads: 2
  points: 2
  desc_dim: 32
  refiner_channels: 2
  refiner_hidden: 64
  matches: 256
  ransac_threshold_m: 7.1  # the paper's 2.5 m is 1.4 of its 1.78 m cells; these cells are 5.07 m
  known_yaw: given         # the paper config solves the yaw too (FG2); these CPU configs are measured on
                           # translation (tests/test_learning.py), and at 5 m cells a solved yaw costs steps
train:
  epochs: 30
  lr: 1.0e-3
  match_samples: 256
  vce_weight: 0.1          # small data, few steps: let matching lead (VCE's metre-scale gradients dominate early)
  checkpoint_every: 0
stream:
  batch_size: 8
  num_workers: 0
