"""Dataset layouts -> source index (one planned sample per row). Sources never decode images.

To add a layout: write ``pipeline/prepare/sources/<name>.py`` with a ``read(root, config, accept)`` and a
``SOURCE = Source(...)`` (pipeline/prepare/sources/common.py), list it in ``SOURCES`` below and describe the
dataset that reads it in ``pipeline/settings/datasets.py``.
"""

from __future__ import annotations

from pipeline.prepare.sources import dressd, vigor
from pipeline.prepare.sources.common import LayoutError, Source, SourceIndex
from pipeline.settings.datasets import dataset_kind

SOURCES: dict[str, Source] = {source.name: source for source in (vigor.SOURCE, dressd.SOURCE)}


def source_of(dataset: str) -> Source:
    """The source of the layout that ``dataset`` reads; an error naming both when none is registered."""
    layout = dataset_kind(dataset).layout
    if layout not in SOURCES:
        raise LayoutError(f"dataset {dataset!r} reads the {layout!r} layout, which has no source in "
                          f"pipeline/prepare/sources (known: {', '.join(SOURCES)})")
    return SOURCES[layout]


def read_source(dataset: str, root: str, config: dict, accept: set[str] | None = None) -> SourceIndex:
    """The source index of ``root`` in the layout that ``dataset`` reads."""
    return source_of(dataset).read(root, config, accept)
