#!/usr/bin/env bash
# The declared floors, checked: a fresh venv with every dependency at the lowest version pyproject.toml
# allows (torch excepted: the CPU build this machine carries, since users bring their own torch), the
# project installed without dependencies, then a smoke subset of the suite.
#   bench/floors.sh [VENV_DIR]        (default /tmp/vb-floors; needs PyPI)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-/tmp/vb-floors}
TORCH=${VB_TORCH:-torch==2.13.0}
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "$TORCH"
# Every runtime floor of pyproject.toml as its release series (==X.Y.*), plus the test tools.
floors=$("$VENV/bin/python" - <<'PY'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
for d in deps:
    name, floor = re.match(r"([A-Za-z0-9_.\-\[\]]+)\s*>=\s*([0-9.]+)", d).groups()
    if not name.startswith("torch"):
        print(f"{name}=={floor}.*")  # the floor release series (opencv has no plain 4.11)
PY
)
echo "floors: $(echo $floors)"
"$VENV/bin/python" -m pip install -q $floors "pytest>=8" "pytest-timeout>=2.2"
"$VENV/bin/python" -m pip install -q --no-deps -e .
"$VENV/bin/python" -m pip list --format=freeze | grep -iE "^(numpy|opencv|simplejpeg|pyarrow|dask|distributed|click|pyyaml|jsonschema|fsspec|tqdm|transformers|torch)=="
"$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/test_members.py tests/test_config.py tests/test_geometry.py \
  tests/test_model_stages.py tests/test_stream.py::test_exactly_once_and_equal_batches \
  tests/test_prepare_vigor.py::test_contract_outputs_exist_and_counts_add_up tests/test_prepare_vigor.py::test_camera_matches_true_camera_within_one_pixel
