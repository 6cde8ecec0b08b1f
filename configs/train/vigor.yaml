# `pipeline train` defaults: the paper's configuration (Sec. 4.2). Override with --set.
model:
  bev_n: 41
  extent_m: 71.0
  heights: 11
  z_min: -10.0
  z_max: 10.0
  layers: 6
  d_model: auto            # FG2: the BEV queries keep the DINOv2 width (1024 for ViT-L/14)
  ffn_dim: auto            # FG2: FFN hidden = d_model (1024); 0 = twice d_model
  activation: relu         # the encoder FFN's (FG2's mmcv FFN) | gelu
  token_input: raw         # raw: DINOv2 tokens are the attention values (FG2; d_model = feature width) | projected
  query_pos: none          # FG2's BEV queries carry no positional embedding | learned
  query_init: uniform      # FG2's torch.rand queries | normal (std 0.02)
  height_offsets: shared   # one set of sampling offsets and weights at every height (FG2) | per_height
  attn_dropout: 0.1        # on each attention output (mmcv MultiScaleDeformableAttention's default)
  heads: 8
  points: 4
  desc_dim: 128
  head: fg2                # FG2's per-view heads: residual conv blocks -> linear-attention transformer -> L2
  head_channels: [512, 256, 128]
  head_layers: 3
  tau: 0.1
  surface: accumulated     # accumulated | weighted | max (supplementary "detailed ablation") | fg2 (FG2's fusion)
  dustbin: vector          # vector: a score per BEV cell and direction | scalar: FG2's one score
  refiner: true
  refiner_local: true
  refiner_global: true
  refiner_gate: true
  refiner_channels: 4
  refiner_hidden: 256
  matches: 1024
  eval_matches: multinomial  # at test: FG2's seeded multinomial draw of `matches` | topk (the largest entries)
  match_replacement: false   # FG2 draws matches, RANSAC sets and anchors without replacement
  ransac_threshold_m: 2.5  # RANSAC inlier distance at test (suppl. D)
  feature_dim: auto        # channels of the cached DINOv2 tokens, read from the data
  known_yaw: solve         # known orientation: solve (FG2 and the paper's FG2+: full Procrustes, yaw error
                           # reported) | given (the true heading is handed to the solver: translation only)
train:
  epochs: 100
  lr: 1.0e-4
  lr_schedule: constant    # constant | cosine (decays to 0 at max_steps, which it needs)
  warmup_steps: 0          # linear warm-up from lr / warmup_steps (either schedule)
  weight_decay: 1.0e-2
  seed: 0
  vce_points: 100
  vce_extent_m: 5.0
  match_anchors: matches   # InfoNCE anchors: matches (FG2: the sampled predicted matches, each cell once) | uniform
  match_samples: 1024      # anchors per direction when match_anchors is uniform
  height_k: 100.0
  use_height_loss: true
  vce_weight: 1.0          # the paper: L = L_VCE + L_M + L_height
  match_weight: 1.0
  height_weight: 1.0
  max_steps: null
  checkpoint_every: 500
  sat_jitter_m: 0.0        # > 0: centre the satellite grid up to this many metres from the crop centre (augmentation)
stream:
  batch_size: 48           # the paper's batch (over all GPUs)
  num_workers: 0            # cached features: one process per rank is fastest (118 MB batches; BENCHMARKS.md,
                           # "Cached-feature bandwidth"); raise it for the online backbone, which decodes images
  decode_threads: 1
  dequantize: device       # int8 features: int8 + per-token scales to the device, multiplied there | cpu
  orientation: known       # known | unknown | 20 | 30
  shuffle_buffer: 256
  cities: null             # e.g. Seattle,Chicago: only these cities' samples (training, validation, evaluation)
  keys: null               # a file of keys (one per line) or key1,key2: only these training samples
  val_split: auto          # <protocol>/val for a <protocol>/train split | a split name | none
backbone:
  source: cached           # cached: the dataset's grd_dino / sat_dino tokens | online: DINOv2 on the streamed images
  weights: null            # online: local DINOv2 folder (--dinov2 PATH)
  pano_input: [714, 1428]  # online: [h, w] fed to the backbone (as `prepare`'s dinov2 section)
  sat_input: [630, 630]
  normalize: none          # none | imagenet
