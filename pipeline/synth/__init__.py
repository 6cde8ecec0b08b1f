"""Synthetic worlds rendered into the real on-disk dataset layouts (for tests and demos).

May import: storage, settings and ``viewbridge``; never the prepare job it feeds or the stream.
"""

from pipeline.synth.dressd_layout import write_dressd_world
from pipeline.synth.vigor_layout import write_vigor_world

WRITERS = {"vigor": write_vigor_world, "dressd": write_dressd_world}  # layout -> world writer
