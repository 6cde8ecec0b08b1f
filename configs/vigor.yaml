# Defaults of `pipeline prepare --dataset vigor`. Override any key with --set key=value
# (e.g. --set pano.height=256 --set shard_size=500). The resolved config is stored in the
# manifest with its hash; a changed config never silently resumes an older output.
dataset: vigor
labels: auto            # auto (splits__corrected/ if present, else splits/) | corrected | original | <folder>
semi_positives: false   # true: also write the 3 semi-positive tiles of every panorama (keys *_sp1..3)
val_fraction: 0.2       # share of each protocol's training panoramas held out (seeded hash of the key)
split_seed: 0
shard_size: 1000        # samples per shard, at most; shards never mix split groups
max_error_rate: 1.0     # fail the job (exit 1) when quarantined / input exceeds this
source_sizes:           # what the raw files must measure ([height, width]); others -> bad_size
  pano: [1024, 2048]
  sat: [640, 640]
pano:
  height: 714           # FG2's DINOv2 ViT-L/14 input (51 x 102 tokens); multiples of 14
  width: 1428
  jpeg_quality: 95
sat:
  size: 630             # output pixels (45 x 45 tokens of 14 px)
  gsd: 0.12             # metres per output pixel: 75.6 m, the largest VIGOR tile (San Francisco)
  codec: png            # png (lossless) | jpg
  jpeg_quality: 95
  png_level: 3
