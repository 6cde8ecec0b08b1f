"""What the benchmarks share: synthetic worlds (rendered once per folder, reused by later runs),
the command line every script starts with, and a folder served over HTTP on 127.0.0.1."""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path


def synth_world(folder: Path, layout: str, panoramas: int, workers: int = 2) -> Path:
    """A synthetic ``vigor`` (at VIGOR's source sizes) or ``dressd`` world in ``folder``, rendered
    unless already there."""
    from pipeline.synth.dressd_layout import write_dressd_world
    from pipeline.synth.vigor_layout import write_vigor_world

    if not (folder / "_synth" / "truth.json").exists():
        writer = write_vigor_world if layout == "vigor" else write_dressd_world
        writer(folder, panoramas=panoramas, seed=0, workers=workers)
    return folder


def parse_args(doc: str | None, panoramas: int, work: str, *extra: tuple[str, dict]) -> argparse.Namespace:
    """``--panoramas`` (world size) and ``--work`` (where worlds and outputs are kept), plus the
    script's own ``(flag, add_argument keywords)``."""
    ap = argparse.ArgumentParser(description=doc)
    ap.add_argument("--panoramas", type=int, default=panoramas)
    ap.add_argument("--work", default=work)
    for flag, options in extra:
        ap.add_argument(flag, **options)
    return ap.parse_args()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def served(directory: Path) -> Iterator[str]:
    """``python -m http.server`` (no Range support, like many plain servers) over ``directory``;
    yields its base URL."""
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "http.server", "--bind", "127.0.0.1", str(port),
                               "--directory", str(directory)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.terminate()
        server.wait()
