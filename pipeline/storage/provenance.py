"""Which code made an output: the package version and the git commit, recorded in manifests,
checkpoints and result tables, and printed by ``pipeline --version``.

A checkout asks git (a tree with uncommitted changes is marked ``+dirty``); an installed wheel has no
repository, so ``setup.py`` records the commit it was built from in ``pipeline/_build.json``.
"""

from __future__ import annotations

import functools
import json
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # pipeline/
BUILD_INFO = PACKAGE_DIR / "_build.json"


def package_version() -> str:
    """The installed distribution's version, else the source tree's ``pipeline.__version__``."""
    try:
        return metadata.version("viewbridge")
    except metadata.PackageNotFoundError:
        from pipeline import __version__

        return __version__


def git_commit(folder: Path) -> str | None:
    """``<sha>`` or ``<sha>+dirty`` of the repository holding ``folder``; None outside one."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    if git("rev-parse", "--show-toplevel") != str(folder.parent):
        return None  # not this project's own checkout (a wheel inside someone else's repository)
    sha = git("rev-parse", "HEAD")
    if not sha:
        return None
    return f"{sha}+dirty" if git("status", "--porcelain", "--untracked-files=no") else sha


@functools.lru_cache(maxsize=1)
def commit() -> str | None:
    """The commit this code came from: the checkout's, or the one the wheel recorded at build time."""
    if BUILD_INFO.is_file():
        try:
            return json.loads(BUILD_INFO.read_text()).get("commit")
        except (OSError, ValueError):
            return None
    return git_commit(PACKAGE_DIR)


def code_version() -> str:
    """``<version>`` or ``<version>+g<short sha>[.dirty]`` (PEP 440's local label)."""
    sha = commit()
    if not sha:
        return package_version()
    short, dirty = sha.split("+")[0][:12], sha.endswith("+dirty")
    return f"{package_version()}+g{short}{'.dirty' if dirty else ''}"


def command_line() -> str:
    """The command that is running, as a shell would take it."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def provenance(**files: str) -> dict[str, str]:
    """Columns naming what made a result: ``<name>_sha256`` of each file given, the code version and
    the command line."""
    from pipeline.storage.remote import file_digest

    return {**{f"{name}_sha256": file_digest(path)[1] for name, path in files.items()},
            "code_version": code_version(), "command": command_line()}
