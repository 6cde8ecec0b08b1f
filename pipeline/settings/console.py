"""What the commands print and log: ``-q`` / ``-v`` for every command, through stdlib logging.

Default: the commands' result lines on stdout, warnings and errors on stderr, Dask's logs at ERROR,
the model libraries' (transformers, huggingface_hub) at ERROR. ``-q``: errors only (no result lines,
no progress bars). ``-v``: INFO from this project, Dask and the model loaders; ``-vv``: DEBUG.
"""

from __future__ import annotations

import logging
import os

import click

LOG = logging.getLogger("pipeline")
_state = {"verbosity": 0}
LIBRARY_LOGGERS = ("distributed", "transformers", "huggingface_hub")


def configure(verbosity: int) -> None:
    """Set up logging for ``verbosity`` (-1 quiet, 0 default, 1 -v, 2 -vv)."""
    _state["verbosity"] = verbosity
    level = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(verbosity, logging.DEBUG)
    handler = logging.StreamHandler()  # stderr
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    for name in LIBRARY_LOGGERS:  # chatty below ERROR unless asked for
        logging.getLogger(name).setLevel(library_log_level())
    if verbosity <= 0:
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
        os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")


def verbosity() -> int:
    return _state["verbosity"]


def library_log_level() -> int:
    """The level for Dask's (and the model libraries') logs: ERROR unless ``-v`` asked for more.
    Applied again after Dask is imported, since importing it sets its own levels."""
    v = _state["verbosity"]
    return logging.ERROR if v <= 0 else logging.INFO if v == 1 else logging.DEBUG


def quiet() -> bool:
    return _state["verbosity"] < 0


def say(message: str, err: bool = False) -> None:
    """A command's output line: stdout (``err``: stderr), silenced by ``-q``."""
    if not quiet():
        click.echo(message, err=err)


def progress(no_progress: bool = False) -> bool:
    """Whether to draw progress bars: not under ``-q`` or ``--no-progress``."""
    return not (no_progress or quiet())
