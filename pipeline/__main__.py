"""`python -m pipeline ...` (and `torchrun -m pipeline train ...`)."""

from pipeline.cli import entry

entry()
