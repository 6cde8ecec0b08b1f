"""What the layout writers share: the city registry the render pool forks with, ids, files."""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.synth.city import City

PANOID_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"
SCENES: dict[str, City] = {}  # city name -> scene; filled before the render pool forks


def panoid(rng: np.random.Generator) -> str:
    return "".join(rng.choice(list(PANOID_CHARS), 22))


def run_pool(jobs: list[tuple], workers: int) -> None:
    """Run (function, argument) jobs in forked processes that see SCENES."""
    with ProcessPoolExecutor(max_workers=max(workers, 1), mp_context=mp.get_context("fork")) as pool:
        futures = [pool.submit(fn, arg) for fn, arg in jobs]
        for f in tqdm(futures, desc="render", unit="img", disable=not os.isatty(2)):
            f.result()
    SCENES.clear()


def write_lines(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))  # like the real split files: no trailing newline


def save_scene(out: Path, city: str, scene: City) -> None:
    (out / "_synth").mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "_synth" / f"{city}_scene.npz", boxes=scene.boxes, kinds=scene.kinds,
                        origin_en=np.asarray(scene.origin_en))
