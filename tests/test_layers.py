"""The import layers in pyproject.toml ([tool.importlinter]) hold: no upward import, no cycle, and
viewbridge never imports pipeline; the check fails on a tree that breaks them."""

import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = str(Path(sys.executable).parent / "lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([LINT, "--config", str(root / "pyproject.toml"), "--no-cache"], capture_output=True,
                          text=True, timeout=300, cwd=root, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})


def test_the_layer_contracts_are_kept():
    run = _lint(REPO)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "4 kept, 0 broken" in run.stdout


def test_an_upward_import_and_a_cycle_break_them(tmp_path):
    for name in ("pipeline", "viewbridge"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "_data"))
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    records = tmp_path / "pipeline" / "storage" / "records.py"
    records.write_text(records.read_text() + "\n\ndef _late():\n    from pipeline.prepare import job  # noqa\n")
    geometry = tmp_path / "viewbridge" / "geometry.py"
    geometry.write_text(geometry.read_text() + "\n\ndef _late():\n    from pipeline.storage import remote  # noqa\n")
    run = _lint(tmp_path)
    assert run.returncode == 1
    assert "pipeline.storage.records -> pipeline.prepare.job" in run.stdout
    assert "viewbridge.geometry -> pipeline.storage.remote" in run.stdout


def test_each_package_says_what_it_may_import_and_the_tree_is_the_code():
    import importlib.util

    import tomllib

    layers = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]["layers"]
    packages = [name for layer in layers for name in layer.split(" | ") if (REPO / name.replace(".", "/")).is_dir()]
    assert len(packages) == 9
    for name in packages:
        doc = (REPO / name.replace(".", "/") / "__init__.py").read_text()
        assert "May import:" in doc, f"{name}/__init__.py does not say what it may import"
    spec = importlib.util.spec_from_file_location("tree", REPO / "docs" / "tree.py")
    tree = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tree)
    assert tree.written() == tree.tree(), "docs/architecture.md's tree is stale: run python docs/tree.py --write"
    for package in packages:
        assert f"{package.rsplit('.', 1)[1]}/" in tree.written()
