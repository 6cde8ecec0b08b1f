"""Dataset layouts -> source index (one planned sample per row). Sources never decode images."""

from __future__ import annotations

from viewbridge.errors import UserError


def read_source(dataset: str, root: str, config: dict, accept: set[str] | None = None):
    """The source index of ``root`` in the layout that ``dataset`` reads."""
    if dataset == "vigor":
        from pipeline.sources.vigor import read_vigor

        return read_vigor(root, config["labels"], config["semi_positives"], config["val_fraction"],
                          config["split_seed"])
    if dataset in ("dressd", "cvfm"):
        from pipeline.sources.dressd import read_dressd

        return read_dressd(root, config["val_fraction"], config["split_seed"], accept)
    raise UserError(f"unknown dataset {dataset!r}")
