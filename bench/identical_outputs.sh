#!/usr/bin/env bash
# Are prepare's, build-cvfm's and predict-matches' outputs byte-identical at two commits, for the same inputs?
#   bench/identical_outputs.sh BASE [OTHER]      (OTHER defaults to HEAD)
# Both commits run from git worktrees with this checkout's .venv, on one synthetic VIGOR world and one
# DReSS-D world, both prepared with tiny DINOv2 features; every shard (images and dinov2), index.parquet,
# quarantine.parquet and CVFM file is hashed. The manifests are compared without `code_version`, which
# names the commit by design. One checkpoint (OTHER's code, a few steps on OTHER's VIGOR features) predicts
# matches on each side's CVFM pairs; the match tables are compared row for row (their metadata names
# each side's paths).
set -euo pipefail
base=${1:?usage: bench/identical_outputs.sh BASE [OTHER]}; other=${2:-HEAD}
repo=$(cd "$(dirname "$0")/.." && pwd); py="$repo/.venv/bin/python"
work=$(mktemp -d); trap 'git -C "$repo" worktree remove --force "$work/a" >/dev/null 2>&1 || true;
  git -C "$repo" worktree remove --force "$work/b" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
git -C "$repo" worktree add -q --detach "$work/a" "$base"
git -C "$repo" worktree add -q --detach "$work/b" "$other"
cd "$work"
PYTHONPATH="$work/b" "$py" -m pipeline synth --out "$work/vigor" --panoramas 24 --pano-size 256x512 >/dev/null
PYTHONPATH="$work/b" "$py" -m pipeline synth --layout dressd --out "$work/dressd" --panoramas 12 >/dev/null
PYTHONPATH="$work/b" "$py" -m pipeline models tiny --out "$work/models" >/dev/null
small=(--set source_sizes.pano=[256,512] --set pano.height=126 --set pano.width=252 --set sat.size=126 --set sat.gsd=0.6)
features=(--stages images,dinov2 --dinov2 "$work/models/dinov2" --set dinov2.pano_input=[126,252]
          --set dinov2.sat_input=[126,126])
cd "$work"  # `python -m` puts the working folder first on sys.path: never this checkout's code
for side in a b; do  # no -q: an older commit may not have it
  PYTHONPATH="$work/$side" "$py" -m pipeline prepare --dataset vigor --root "$work/vigor" --out "$work/$side-vigor" \
    --workers 1 --no-progress "${small[@]}" "${features[@]}" >/dev/null
  PYTHONPATH="$work/$side" "$py" -m pipeline build-cvfm --root "$work/dressd" --out "$work/$side-cvfm" --workers 1 \
    --no-progress --set pano.height=252 --set pano.width=504 --set sat.size=320 --set sat.gsd=0.24 "${features[@]}" >/dev/null
done
PYTHONPATH="$work/b" "$py" -m pipeline train --manifest "$work/b-vigor/manifest.json" --config quick --out "$work/run" \
  --set train.max_steps=3 --set stream.batch_size=4 >/dev/null
for side in a b; do
  PYTHONPATH="$work/$side" "$py" -m pipeline predict-matches --cvfm "$work/$side-cvfm/manifest.json" \
    --checkpoint "$work/run/last.pt" --out "$work/$side-matches.parquet" --no-progress >/dev/null
done
PYTHONPATH="$work/a" "$py" -c "import pipeline, sys; sys.exit(not pipeline.__file__.startswith('$work/a'))" \
  || { echo "the base commit's code did not run" >&2; exit 2; }
"$py" - "$work" <<'PY'
import hashlib, json, sys
from pathlib import Path
work = Path(sys.argv[1])
def digests(root):
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and (p.suffix in (".tar", ".parquet", ".npz"))]
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
same = True
for name in ("vigor", "cvfm"):
    a, b = digests(work / f"a-{name}"), digests(work / f"b-{name}")
    diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    ma, mb = (json.loads((work / f"{s}-{name}" / "manifest.json").read_text()) for s in "ab")
    for m in (ma, mb):
        m.pop("code_version")
    print(f"{name}: {len(a)} files hashed; {len(diff)} differ{': ' + ', '.join(diff[:5]) if diff else ''}; "
          f"manifest without code_version {'identical' if ma == mb else 'DIFFERS'}")
    same &= not diff and ma == mb
import pyarrow.parquet as pq
ta, tb = (pq.read_table(work / f"{s}-matches.parquet") for s in "ab")
rows = ta.replace_schema_metadata(None).equals(tb.replace_schema_metadata(None))
print(f"predict-matches: {ta.num_rows} matches; {'identical' if rows else 'DIFFER'} row for row")
same &= rows
sys.exit(0 if same else 1)
PY
