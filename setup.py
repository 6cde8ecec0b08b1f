"""Packaging beyond pyproject.toml: the top-level configs/ and manifests/ ship as package data.

The checkout keeps them at the top, where users look for them; the wheel carries them under
``pipeline/_data/`` (``pipeline/resources.py`` finds either).
"""

from setuptools import find_packages, setup

DATA = {"pipeline._data.configs": "configs", "pipeline._data.configs.train": "configs/train",
        "pipeline._data.manifests": "manifests"}

setup(packages=find_packages(include=["pipeline*", "viewbridge*"]) + list(DATA), package_dir=DATA,
      package_data={package: ["*.yaml", "*.json"] for package in DATA}, include_package_data=False)
