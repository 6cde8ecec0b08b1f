#!/usr/bin/env bash
# Are prepare's and build-cvfm's outputs byte-identical at two commits, for the same inputs?
#   bench/identical_outputs.sh BASE [OTHER]      (OTHER defaults to HEAD)
# Both commits run from git worktrees with this checkout's .venv, on one synthetic VIGOR world and one
# DReSS-D world; every shard, index.parquet, quarantine.parquet and CVFM file is hashed. The manifests
# are compared without `code_version`, which names the commit by design.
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
small=(--set source_sizes.pano=[256,512] --set pano.height=128 --set pano.width=256 --set sat.size=128 --set sat.gsd=0.6)
cd "$work"  # `python -m` puts the working folder first on sys.path: never this checkout's code
for side in a b; do  # no -q: an older commit may not have it
  PYTHONPATH="$work/$side" "$py" -m pipeline prepare --dataset vigor --root "$work/vigor" --out "$work/$side-vigor" \
    --workers 1 --no-progress "${small[@]}" >/dev/null
  PYTHONPATH="$work/$side" "$py" -m pipeline build-cvfm --root "$work/dressd" --out "$work/$side-cvfm" --workers 1 \
    --no-progress --set pano.height=256 --set pano.width=512 --set sat.size=320 --set sat.gsd=0.24 >/dev/null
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
sys.exit(0 if same else 1)
PY
