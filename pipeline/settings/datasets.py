"""The datasets the pipeline builds, one description each: which source layout a dataset reads,
which command builds it, whether its samples carry correspondence fields and how large the full
dataset is. Every difference between datasets is read from here, never from a name check.

To add a dataset: one row in ``DATASETS`` (and, for a new layout, a source in ``pipeline/prepare/sources``
and a config ``configs/<name>.yaml``); the CLI's choices and the manifest schema's enum follow.
"""

from __future__ import annotations

from dataclasses import dataclass

from viewbridge.errors import UserError


@dataclass(frozen=True)
class DatasetKind:
    name: str  # the manifest's ``dataset`` and the config's name
    layout: str  # the source layout it reads (pipeline/prepare/sources) and that `synth --layout` writes
    command: str  # the command that builds it: "prepare" (``--dataset name``) or "build-cvfm"
    full_size: int | None = None  # samples of the full dataset; None where no count is published
    full_size_words: str = ""  # whose samples they are, "{n}" standing for the size ("VIGOR's {n} panoramas")
    correspondence: bool = False  # samples carry correspondence fields (``cvfm.npz``): the matching benchmark

    @property
    def full_size_text(self) -> str:
        """The full size in words, for the report and the summary ("VIGOR's 105,214 panoramas")."""
        return self.full_size_words.format(n=f"{self.full_size:,}") if self.full_size else ""


DATASETS: dict[str, DatasetKind] = {kind.name: kind for kind in (
    DatasetKind("vigor", "vigor", "prepare", 105_214, "VIGOR's {n} panoramas"),
    DatasetKind("dressd", "dressd", "prepare"),
    # CVFM pairs are DReSS-D pairs with correspondence fields (the paper's abstract: 32,509 pairs)
    DatasetKind("cvfm", "dressd", "build-cvfm", 32_509, "the paper's {n} CVFM pairs", correspondence=True),
)}
PREPARE_DATASETS = tuple(name for name, kind in DATASETS.items() if kind.command == "prepare")
LAYOUTS = tuple(dict.fromkeys(kind.layout for kind in DATASETS.values()))


class UnknownDatasetError(UserError):
    pass


def dataset_kind(name: str) -> DatasetKind:
    """The description of dataset ``name``; an error naming it and the known ones otherwise."""
    if name not in DATASETS:
        raise UnknownDatasetError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return DATASETS[name]
