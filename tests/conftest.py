"""Shared fixtures: one synthetic VIGOR world per test session, and helpers to run the job.

Under pytest-xdist every worker is its own process with its own session fixtures; the worlds,
models and datasets below are built once per test run all the same (:func:`built_once`), by
whichever worker asks first, and read by the others.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from filelock import FileLock

from pipeline.prepare.job import PrepareResult, prepare
from pipeline.prepare.sources import vigor
from pipeline.prepare.sources.vigor import read_vigor
from pipeline.settings.config import load_config
from pipeline.synth.vigor_layout import write_vigor_world


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory):
    """Verification stamps and caches of the tests stay out of the user's home."""
    os.environ["VIEWBRIDGE_CACHE"] = str(tmp_path_factory.mktemp("vb-cache"))


def built_once(tmp_path_factory, name: str, build) -> tuple[Path, object]:
    """``(folder, build(folder))``, built once per test run: the first worker to ask builds it under a
    file lock and records the result (a PrepareResult, a dict of paths, None) as JSON; the others
    wait for the lock and read it. A build that failed half-way is redone by the next one to ask."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "built-once"
    root.mkdir(exist_ok=True)
    folder, record = root / name, root / f"{name}.json"
    with FileLock(str(root / f"{name}.lock")):
        if not record.is_file():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            result = build(folder)
            record.write_text(json.dumps(_as_json(result)))
        return folder, _from_json(json.loads(record.read_text()))


def _as_json(result):
    if isinstance(result, PrepareResult):
        return {"prepare_result": dataclasses.asdict(result) | {"manifest_path": str(result.manifest_path)}}
    return {"value": {k: str(v) for k, v in result.items()} if isinstance(result, dict) else result}


def _from_json(record):
    if "prepare_result" in record:
        fields = record["prepare_result"]
        return PrepareResult(**fields | {"manifest_path": Path(fields["manifest_path"])})
    return record["value"]


SMALL = ("shard_size=3", "pano.height=128", "pano.width=256", "sat.size=128", "sat.gsd=0.6")


def synth_world(tmp_path_factory, layout: str, panoramas: int) -> Path:
    """The synthetic world in the ``vigor`` or ``dressd`` layout with this many panoramas (seed 0, two
    render processes), built once per test run."""
    from pipeline.synth import WRITERS

    def render(root: Path) -> None:
        WRITERS[layout](root, panoramas=panoramas, seed=0, workers=2)

    return built_once(tmp_path_factory, f"{layout}_world_{panoramas}", render)[0]


@pytest.fixture(scope="session")
def vigor_world(tmp_path_factory) -> Path:
    return synth_world(tmp_path_factory, "vigor", 32)


@pytest.fixture(scope="session")
def truth(vigor_world) -> dict:
    return json.loads((vigor_world / "_synth" / "truth.json").read_text())


@pytest.fixture(scope="session")
def small_prepared(vigor_world, tmp_path_factory) -> tuple[Path, PrepareResult]:
    """The world prepared once with the small config, and the job's result; tests that damage it work
    on a copy."""
    return built_once(tmp_path_factory, "small_dataset", lambda out: run_prepare(vigor_world, out))


@pytest.fixture(scope="session")
def small_dataset(small_prepared) -> Path:
    return small_prepared[0]


@pytest.fixture
def world_copy(vigor_world, tmp_path) -> Path:
    """A private copy of the world that a test may corrupt."""
    dst = tmp_path / "world"
    shutil.copytree(vigor_world, dst)
    return dst


@pytest.fixture
def dataset_copy(small_dataset, tmp_path) -> Path:
    """A private copy of the prepared small dataset that a test may damage."""
    dst = tmp_path / "ds"
    shutil.copytree(small_dataset, dst)
    return dst


def small_config(*extra: str) -> dict:
    return load_config("vigor", overrides=SMALL + extra)


def run_prepare(root: Path, out: Path, config: dict | None = None, workers: int = 2, **kw):
    config = config or small_config()
    source = vigor.read(str(root), config)
    return prepare(source, config, out, workers=workers, progress=False, **kw)


def shard_bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "shards").rglob("*.tar"))}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster():
    """A real `dask scheduler` and two `dask worker` processes on 127.0.0.1."""
    from dask.distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    time.sleep(1.0)
    for _ in range(2):
        procs.append(subprocess.Popen([str(bindir / "dask"), "worker", address, "--nthreads", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
    try:
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


MODEL_SMALL = ("dinov2.pano_input=[126,252]", "dinov2.sat_input=[126,126]", "height.size=32",
               "dinov2.batch_size=4", "height.batch_size=4")


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory) -> dict:
    from pipeline.model_stages.models import make_tiny_models

    return built_once(tmp_path_factory, "tiny_models", make_tiny_models)[1]


def model_config(tiny_models: dict, *extra: str) -> dict:
    config = small_config(*MODEL_SMALL, *extra)
    config["dinov2"]["weights"] = tiny_models["dinov2"]
    config["height"]["weights"] = tiny_models["depth-anything"]
    return config


FEATURED_STAGES = ("images", "dinov2", "height")


@pytest.fixture(scope="session")
def featured_prepared(vigor_world, tiny_models, tmp_path_factory) -> tuple[Path, PrepareResult]:
    """The world prepared once with every stage (tiny DINOv2 and Depth Anything), and the job's result:
    the dataset of the model-stage, training and checkpoint tests; tests that damage it work on a copy."""
    return built_once(tmp_path_factory, "featured_dataset", lambda out: run_prepare(
        vigor_world, out, model_config(tiny_models), stages=FEATURED_STAGES))


@pytest.fixture(scope="session")
def featured_dataset(featured_prepared) -> Path:
    return featured_prepared[0]


LEARNING_WORLD = ("pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3", "shard_size=16",
                  "dinov2.pano_input=[252,504]", "dinov2.sat_input=[252,252]", "val_fraction=0.05",
                  "source_sizes.pano=[512,1024]")
WIDE = str(Path(__file__).resolve().parents[1] / "configs" / "train" / "wide.yaml")


@pytest.fixture(scope="session")
def learning_dataset(tiny_models, tmp_path_factory) -> Path:
    """A 500-panorama VIGOR world (379 train / 100 test, half VIGOR's panorama size) with features."""
    root, out = tmp_path_factory.mktemp("learn_world"), tmp_path_factory.mktemp("learn_ds")
    write_vigor_world(root, panoramas=500, seed=0, workers=2, test_fraction=0.2, pano_size=(512, 1024))
    config = model_config(tiny_models, *LEARNING_WORLD)
    source = read_vigor(str(root), config["labels"], config["semi_positives"], config["val_fraction"],
                        config["split_seed"])
    prepare(source, config, out, workers=2, progress=False, stages=("images", "dinov2"))
    return out


@pytest.fixture(scope="session")
def wide_model(learning_dataset, tmp_path_factory) -> Path:
    """`configs/train/wide.yaml` trained on the learning world's same-area training split (about
    4 minutes on 2 cores): the trained model of the learning test and of the CVFM matching tests."""
    import torch

    from pipeline.commands.training import run_train, train_config

    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("wide")
    run_train(str(learning_dataset / "manifest.json"), "same_area/train", train_config(WIDE, ()), out,
              log=lambda *_: None)
    return out / "last.pt"


@pytest.fixture(scope="session")
def dressd_world(tmp_path_factory) -> Path:
    return synth_world(tmp_path_factory, "dressd", 12)


def run_source(dataset: str, root: Path, out: Path, *overrides: str, accept=None, **kw):
    from pipeline.prepare.sources import read_source

    config = load_config(dataset, overrides=overrides)
    return prepare(read_source(dataset, str(root), config, accept), config, out, workers=2,
                   progress=False, **kw)
