"""Where the shipped configs and the manifest schema live, in a checkout and in an installed wheel.

A checkout keeps them at the top (``configs/``, ``manifests/``); a wheel carries the same files as
package data under ``pipeline/_data/`` (``setup.py`` maps them there). Every reader asks here.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parents[1]  # pipeline/


def resource_dir(name: str) -> Path:
    """The folder ``configs`` or ``manifests``: the wheel's copy if installed, else the checkout's."""
    installed = _PACKAGE / "_data" / name
    return installed if installed.is_dir() else _PACKAGE.parent / name


CONFIG_DIR = resource_dir("configs")
SCHEMA_PATH = resource_dir("manifests") / "manifest.schema.json"
