# `pipeline build-cvfm`: CVFM correspondence fields from DReSS-D depth (paper Sec. 4.1, suppl. A).
extends: dressd
dataset: cvfm
shard_size: 500
max_distance_m: 30.0      # the paper's valid-area cut (horizontal distance from the camera)
store_images: true        # panorama and satellite crop with each field; false (--fields-only): fields and geometry only
min_valid_fraction: 0.01  # pairs with a smaller valid share of depth pixels are rejected (low_valid_area)
pano:
  height: 512
  width: 1024
sat:
  size: 640               # 76.8 m at 0.12 m/px: covers the 30 m valid area around the camera
  gsd: 0.12               # "1 px ~ 0.12 m" (paper, Tab. 3)
  codec: jpg
  split_shift_px: 0       # correspondence fields need the camera-centred geometry
