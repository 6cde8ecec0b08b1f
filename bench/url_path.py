"""Which code a command's manifest URL passes through: the functions of pipeline/ that receive it, the
modules they sit in, and how often the path climbs back to a higher layer it had left.

    PYTHONPATH=TREE .venv/bin/python -m bench.url_path --tree TREE --work DIR

builds a small VIGOR dataset with tiny DINOv2 features and a CVFM set (with TREE's code), then runs
`pipeline train` and `pipeline predict-matches` in this process under ``sys.settrace``. A *place* is a
function of ``TREE/pipeline`` called with the manifest URL as an argument, or with an object whose
``url`` / ``manifest_url`` is that URL (a Dataset, a StreamConfig); places are counted once, in the
order of their first call. A *climb* is a step of that sequence into a higher layer than the step
before, the layers being TREE's ``pyproject.toml`` layer contract. Run it on two trees (a git worktree
of the older commit) to compare.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import tomllib  # Python 3.11+, like the test suite's layer check


def layers_of(tree: Path) -> list[list[str]]:
    """The layer contract's layers, top first, each a list of module prefixes (none for a tree from
    before the contracts: every module is then in one layer, and no climb is counted)."""
    contracts = tomllib.loads((tree / "pyproject.toml").read_text()).get("tool", {}).get("importlinter", {})
    layers = next((c["layers"] for c in contracts.get("contracts", []) if c.get("type") == "layers"), [])
    return [[m.strip() for m in re.split(r"[|:]", layer)] for layer in layers]


def layer_index(module: str, layers: list[list[str]]) -> int:
    best, index = -1, len(layers)
    for i, layer in enumerate(layers):
        for prefix in layer:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, index = len(prefix), i
    return index


def holds(value, urls: set[str]) -> bool:
    if isinstance(value, str):
        return value in urls
    return any(isinstance(getattr(value, a, None), str) and getattr(value, a) in urls for a in ("url", "manifest_url"))


def trace_command(args: list[str], urls: set[str], package: Path,
                  layers: list[list[str]]) -> tuple[list[tuple[str, str]], set[tuple[str, str]]]:
    """(module, function) of every place, in first-call order, while ``pipeline ARGS`` runs; and every
    upward call seen meanwhile: (caller module, callee module) of a pipeline function calling one of a
    higher layer (a callback, or an import inside a function that the contracts would not see)."""
    from pipeline.cli import main

    places: dict[tuple[str, str], None] = {}
    upward: set[tuple[str, str]] = set()
    prefix = str(package)

    def tracer(frame, event, _arg):
        if event == "call" and frame.f_code.co_filename.startswith(prefix):
            code, module = frame.f_code, frame.f_globals.get("__name__", "?")
            caller = frame.f_back
            if caller is not None and caller.f_code.co_filename.startswith(prefix):
                source = caller.f_globals.get("__name__", "?")
                if layer_index(module, layers) < layer_index(source, layers):
                    upward.add((source, module))
            arguments = [frame.f_locals.get(n) for n in code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]]
            if any(holds(v, urls) for v in arguments):
                places.setdefault((module, code.co_qualname), None)
        return None

    sys.settrace(tracer)
    try:
        main(args, standalone_mode=False)
    finally:
        sys.settrace(None)
    return list(places), upward


def report(name: str, traced: tuple[list[tuple[str, str]], set[tuple[str, str]]], layers: list[list[str]]) -> str:
    places, upward = traced
    indices = [layer_index(m, layers) for m, _ in places]
    climbs = sum(1 for a, b in zip(indices, indices[1:], strict=False) if b < a)
    modules = list(dict.fromkeys(m for m, _ in places))
    edges = ", ".join(f"{a} -> {b}" for a, b in sorted(upward))
    lines = [f"{name}: {len(places)} places in {len(modules)} modules, {climbs} climbs back along the path; "
             f"{len(upward)} upward calls{': ' + edges if upward else ''}"]
    lines += [f"  L{i} {m}.{f}" for (m, f), i in zip(places, indices, strict=True)]
    return "\n".join(lines)


def setup(work: Path) -> dict[str, str]:
    """The datasets and the checkpoint, made with the CLI of the code on PYTHONPATH."""
    def run(*args: str) -> None:
        subprocess.run([sys.executable, "-m", "pipeline", *args], check=True, stdout=subprocess.DEVNULL, cwd=work)

    tokens = ["--set", "dinov2.pano_input=[126,252]", "--set", "dinov2.sat_input=[126,126]"]
    small = ["--set", "source_sizes.pano=[256,512]", "--set", "pano.height=126", "--set", "pano.width=252",
             "--set", "sat.size=126", "--set", "sat.gsd=0.6", *tokens]
    pairs = ["--set", "pano.height=252", "--set", "pano.width=504", "--set", "sat.size=320", "--set", "sat.gsd=0.24",
             *tokens]
    run("synth", "--out", "vigor", "--panoramas", "16", "--pano-size", "256x512")
    run("synth", "--layout", "dressd", "--out", "dressd", "--panoramas", "8")
    run("models", "tiny", "--out", "models")
    run("prepare", "--dataset", "vigor", "--root", "vigor", "--out", "ds", "--workers", "1", "--no-progress",
        "--stages", "images,dinov2", "--dinov2", "models/dinov2", *small)
    run("build-cvfm", "--root", "dressd", "--out", "cvfm", "--workers", "1", "--no-progress",
        "--stages", "images,dinov2", "--dinov2", "models/dinov2", *pairs)
    return {"vigor": "ds/manifest.json", "cvfm": "cvfm/manifest.json"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", required=True, type=Path, help="the checkout whose code runs (on PYTHONPATH)")
    parser.add_argument("--work", required=True, type=Path, help="an empty folder for the datasets")
    opts = parser.parse_args()
    tree, work = opts.tree.resolve(), opts.work.resolve()
    import pipeline

    if not pipeline.__file__.startswith(str(tree)):
        sys.exit(f"pipeline is imported from {pipeline.__file__}, not from {tree}: set PYTHONPATH={tree}")
    work.mkdir(parents=True, exist_ok=True)
    manifests = setup(work)
    layers = layers_of(tree)
    import os

    os.chdir(work)
    train = ["train", "--manifest", manifests["vigor"], "--config", str(tree / "configs/train/quick.yaml"),
             "--out", "run", "--set", "train.max_steps=2", "--set", "stream.batch_size=4"]
    urls = {manifests["vigor"], str(work / manifests["vigor"])}
    print(report("train", trace_command(train, urls, tree / "pipeline", layers), layers))
    predict = ["predict-matches", "--cvfm", manifests["cvfm"], "--checkpoint", "run/last.pt", "--out", "m.parquet",
               "--no-progress"]
    urls = {manifests["cvfm"], str(work / manifests["cvfm"])}
    print(report("predict-matches", trace_command(predict, urls, tree / "pipeline", layers), layers))


if __name__ == "__main__":
    main()
