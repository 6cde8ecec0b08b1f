"""A stream's memory is bounded by a sample, not a shard: peak RSS of one pass, measured in a fresh
process, does not grow when the same samples are stored in one large shard per group."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import run_prepare, small_config

PASS = """
import resource, sys
from pipeline.stream import open_stream
n = sum(len(b["key"]) for b in open_stream(sys.argv[1], "all", fields=("sat", "meta"), batch_size=1, shuffle=False))
print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def peak_rss(manifest: Path, cache: Path) -> tuple[int, int]:
    run = subprocess.run([sys.executable, "-c", PASS, str(manifest)], capture_output=True, text=True, check=True,
                         env={"PATH": "/usr/bin:/bin", "VIEWBRIDGE_CACHE": str(cache), "OMP_NUM_THREADS": "1"})
    samples, rss = map(int, run.stdout.split())
    return samples, rss


@pytest.mark.slow
def test_peak_rss_of_a_pass_does_not_grow_with_shard_size(vigor_world, tmp_path):
    big_images = ("sat.size=2560", "sat.gsd=0.03", "sat.codec=png", "sat.png_level=0")  # ~19.7 MB a crop
    sizes = {}
    for name, shard_size in (("tiny", 1), ("grouped", 1000)):
        run_prepare(vigor_world, tmp_path / name, small_config(*big_images, f"shard_size={shard_size}"), workers=1)
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        sizes[name] = max(s["bytes"] for s in manifest["shards"])
        sizes[f"{name}_rss"] = peak_rss(tmp_path / name / "manifest.json", tmp_path / f"cache-{name}")
    assert sizes["grouped"] > 75e6 and sizes["tiny"] < 25e6  # one shard a group: well over 50 MB
    (n_tiny, rss_tiny), (n_grouped, rss_grouped) = sizes["tiny_rss"], sizes["grouped_rss"]
    assert n_tiny == n_grouped > 0
    assert rss_grouped - rss_tiny < 0.25 * (sizes["grouped"] - sizes["tiny"]), sizes  # no shard held whole
