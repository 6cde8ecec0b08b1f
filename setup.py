"""Packaging beyond pyproject.toml: the top-level configs/ and manifests/ ship as package data,
and the wheel records the commit it was built from.

The checkout keeps configs/ and manifests/ at the top, where users look for them; the wheel carries
them under ``pipeline/_data/`` (``pipeline/settings/resources.py`` finds either). ``pipeline/_build.json``
holds the commit (``pipeline/storage/provenance.py``), since an installed wheel has no repository to ask.
"""

import json
import sys
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py


class BuildWithCommit(build_py):
    """build_py that writes ``pipeline/_build.json`` with the source tree's commit."""

    def run(self):
        super().run()
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from pipeline.storage.provenance import git_commit

        target = Path(self.build_lib) / "pipeline" / "_build.json"
        target.write_text(json.dumps({"commit": git_commit(Path(__file__).resolve().parent / "pipeline")}))


DATA = {"pipeline._data.configs": "configs", "pipeline._data.configs.train": "configs/train",
        "pipeline._data.manifests": "manifests"}

setup(packages=find_packages(include=["pipeline*", "viewbridge*"]) + list(DATA), package_dir=DATA,
      package_data={package: ["*.yaml", "*.json"] for package in DATA}, include_package_data=False,
      cmdclass={"build_py": BuildWithCommit})
