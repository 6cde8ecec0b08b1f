"""Dataset layouts -> source index (one planned sample per row). Sources never decode images.

To add a dataset: write ``pipeline/sources/<name>.py`` with a ``read(root, config, accept)`` and a
``SOURCE = Source(...)`` (pipeline/sources/common.py), list it in ``SOURCES`` below, give it a
config (``configs/<name>.yaml``) and a sample builder (``pipeline/sample_builder.py``).
"""

from __future__ import annotations

from pipeline.sources import dressd, vigor
from pipeline.sources.common import LayoutError, Source, SourceIndex

SOURCES: dict[str, Source] = {"vigor": vigor.SOURCE, "dressd": dressd.SOURCE,
                              "cvfm": dressd.SOURCE}  # CVFM pairs are DReSS-D pairs with correspondence fields
PREPARE_DATASETS = ("vigor", "dressd")  # `prepare --dataset`; CVFM is built by `build-cvfm`


def read_source(dataset: str, root: str, config: dict, accept: set[str] | None = None) -> SourceIndex:
    """The source index of ``root`` in the layout that ``dataset`` reads."""
    if dataset not in SOURCES:
        raise LayoutError(f"unknown dataset {dataset!r}; known: {', '.join(SOURCES)}")
    return SOURCES[dataset].read(root, config, accept)
