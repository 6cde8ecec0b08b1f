# `pipeline build-cvfm`: CVFM correspondence fields from DReSS-D depth (paper Sec. 4.1, suppl. A).
extends: dressd
dataset: cvfm
shard_size: 500
max_distance_m: 30.0      # the paper's valid-area cut: "within 30 m of the ground camera center"
valid_distance: horizontal  # horizontal (on the satellite image's plane; docs/fidelity.md) | 3d (along the ray)
store_images: true        # panorama and satellite crop with each field; false (--fields-only): fields and geometry only
min_valid_fraction: 0.01  # pairs with a smaller valid share of depth pixels are rejected (low_valid_area)
pano:                     # the model's input (FG2's ViT-L/14 preset, as configs/vigor.yaml): a trained model
  height: 714             # reads CVFM panoramas as stored (`pipeline predict-matches`)
  width: 1428
sat:
  size: 630               # 75.6 m at 0.12 m/px (the model's 630 px input): covers the 30 m valid area
  gsd: 0.12               # "1 px ~ 0.12 m" (paper, Tab. 3)
  codec: jpg
  split_shift_px: 0       # correspondence fields need the camera-centred geometry
