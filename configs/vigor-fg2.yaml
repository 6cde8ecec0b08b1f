# FG2's satellite input (vita-epfl/FG2, dataloaders/dataloader_vigor.py), to reproduce FG2† exactly:
# the whole 640-px VIGOR tile resized to 630 px, so each city keeps its own metres per pixel
# (0.1025 to 0.1200 m/px) and no crop is padded. `pipeline prepare --dataset vigor --config configs/vigor-fg2.yaml`.
extends: vigor
sat:
  fit: tile
