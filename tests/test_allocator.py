"""The trainer's allocator setting: freed tensors' memory is reused instead of faulted in again."""

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.settings.allocator import glibc_mallopt

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from pipeline.settings.allocator import keep_freed_memory
    assert keep_freed_memory()
sizes = [3 << 20, 5 << 20, 9 << 20, 2 << 20]  # a training step's mix of a few MB each
for s in sizes:
    np.ones(s // 8)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    arrays = [np.ones(s // 8) for s in sizes]
    del arrays
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _page_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(glibc_mallopt() is None, reason="not glibc")
def test_repeated_step_sized_allocations_stop_faulting_once_freed_memory_is_kept():
    default, kept = _page_faults("default"), _page_faults("keep")
    # 50 rounds of 19 MB: the default returns the blocks and faults ~4,900 pages a round
    assert default > 50 * 1000, default
    assert kept < default / 20, (kept, default)
