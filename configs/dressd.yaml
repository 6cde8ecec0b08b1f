# `pipeline prepare --dataset dressd`: the VIGOR defaults (configs/vigor.yaml) with DReSS-D's sizes.
extends: vigor
dataset: dressd
source_sizes:
  pano: [1024, 2048]
  sat: [1280, 1280]       # satellite.jpg, centred on the camera; GSD from tl_pos.txt corners
  depth: [256, 512]       # depth/North/*.depthmap.jpg: 1/4 of the panorama
depth_format: dressd      # dressd (8-bit JPEG x 0.2 m, >= 250 no hit) | png16_mm | npy_m
sat:
  split_shift_px: 160     # Slice-Loc: the tile moves by (x_rand, y_rand) * 160 px of the split line before
                          # the crop, so the camera sits that far east / south of the crop centre (0: centred)
