# Defaults of `pipeline prepare --dataset vigor`. Override any key with --set key=value
# (e.g. --set pano.height=256 --set shard_size=500). The resolved config is stored in the
# manifest with its hash; a changed config never silently resumes an older output.
dataset: vigor
labels: auto            # auto (splits__corrected/ if present, else splits/) | corrected | original | <folder>
semi_positives: false   # true: also write the 3 semi-positive tiles of every panorama (keys *_sp1..3)
val_fraction: 0.2       # share of each protocol's training panoramas held out (seeded hash of the key)
split_seed: 0
shard_size: 1000        # samples per shard, at most; shards never mix split groups
shard_bytes: 536870912  # 512 MiB: each stage's tar parts stay near this (a ViT-L token shard of 1000 samples,
                        # 14.8 GB, becomes ~29 parts; webdataset's examples use ~1 GB, MosaicML 64 MiB)
max_error_rate: 0.1     # fail the job (exit 1, no manifest) when quarantined / input exceeds this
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
  fit: gsd              # gsd: every crop at sat.gsd about its tile's centre | tile: FG2's whole tile resized to
                        # sat.size (per-city metres per pixel; configs/vigor-fg2.yaml)
  fill: pad             # beyond the tile: pad (black, as every peer) | mosaic (VIGOR: the neighbouring tiles of
                        # the city, placed by the centres in their names; docs/fidelity.md)
  codec: png            # png (lossless) | jpg
  jpeg_quality: 95
  png_level: 3
  png_strategy: default   # zlib strategy: default | rle (faster, larger on aerial imagery) | filtered (BENCHMARKS.md)
# Model stages (`--stages images,dinov2,height`). Each writes its own tar set aligned by key with
# the images stage, so adding or recomputing one never touches the others.
dinov2:
  weights: null           # local folder in the Hugging Face layout (--dinov2 PATH)
  pano_input: [714, 1428] # [h, w] fed to the backbone; multiples of 14 (FG2's ViT-L/14 preset)
  sat_input: [630, 630]
  normalize: none         # none: [0,1] pixels as FG2 (and ViewBridge, built on it) feed them | imagenet
  dtype: float16          # float16 | int8 (per-token scale; fidelity measured and recorded)
  batch_size: 8
height:
  weights: null           # Depth Anything V2 (relative) folder (--depth-model PATH)
  anchor_m: -3.0          # the ground (smallest inverse depth) in the camera frame; paper ablates -1..-5
  scale_rule: range       # range: largest value -> top_m | per_unit: metres_per_unit above the minimum
  top_m: 10.0
  metres_per_unit: 1.0
  size: 158               # stored height map side (px); same extent and centre as the satellite crop
  bev_n: 41               # BEV cells per side for the layer index map
  bev_extent_m: 71.0
  layers: 11              # BEV height layers evenly over [z_min, z_max]
  z_min: -10.0
  z_max: 10.0
  batch_size: 8
models:
  device: auto            # auto (CUDA with fp16 where present) | cpu
  torch_threads: auto     # per worker; auto = cores / workers, so workers do not oversubscribe
  resource: null          # e.g. GPU: model tasks ask the Dask cluster for one unit of this resource
