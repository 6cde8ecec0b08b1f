"""Synthetic worlds the benchmarks share: rendered once per folder, reused by later runs."""

from __future__ import annotations

from pathlib import Path


def vigor_world(folder: Path, panoramas: int, workers: int = 2) -> Path:
    """A synthetic VIGOR world at VIGOR's source sizes in ``folder`` (rendered unless already there)."""
    from pipeline.synth.vigor_layout import write_vigor_world

    if not (folder / "_synth" / "truth.json").exists():
        write_vigor_world(folder, panoramas=panoramas, seed=0, workers=workers)
    return folder


def dressd_world(folder: Path, panoramas: int, workers: int = 2) -> Path:
    """A synthetic DReSS-D world in ``folder`` (rendered unless already there)."""
    from pipeline.synth.dressd_layout import write_dressd_world

    if not (folder / "_synth" / "truth.json").exists():
        write_dressd_world(folder, panoramas=panoramas, seed=0, workers=workers)
    return folder
