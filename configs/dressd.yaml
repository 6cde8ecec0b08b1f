# `pipeline prepare --dataset dressd`: the VIGOR defaults (configs/vigor.yaml) with DReSS-D's sizes.
extends: vigor
dataset: dressd
source_sizes:
  pano: [1024, 2048]
  sat: [1280, 1280]       # satellite.jpg, centred on the camera; GSD from tl_pos.txt corners
  depth: [256, 512]       # depth/North/*.depthmap.jpg: 1/4 of the panorama
depth_format: dressd      # dressd (8-bit JPEG x 0.2 m, >= 250 no hit) | png16_mm | npy_m
