"""The files that hold predicted matches (docs/data-format.md): sparse matches as Parquet with
``COLUMNS``, dense fields and depth-model outputs as one .npz array per key. ``predict-matches``
writes them; ``evaluate-matches`` and ``inspect --matches`` read them."""

from __future__ import annotations

import numpy as np

from pipeline.storage.members import read_npz
from pipeline.storage.remote import read_parquet, read_url
from viewbridge.errors import UserError

COLUMNS = ("key", "rank", "grd_x", "grd_y", "sat_x", "sat_y", "score")


class MatchFileError(UserError):
    pass


def load_predictions(path: str) -> dict:
    """key -> (grd_xy, sat_xy) sorted by rank, from Parquet with the documented columns."""
    table = read_parquet(path)
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise MatchFileError(f"{path}: missing column(s) {', '.join(missing)}; expected "
                              f"{', '.join(COLUMNS)} (coordinates in the stored panorama and satellite "
                              "image; rank 0 = best)")
    cols = {c: table[c].to_numpy(zero_copy_only=False) for c in COLUMNS}
    order = np.lexsort((cols["rank"], cols["key"]))
    out: dict = {}
    keys = cols["key"][order]
    grd = np.stack([cols["grd_x"], cols["grd_y"]], 1)[order].astype(np.float64)
    sat = np.stack([cols["sat_x"], cols["sat_y"]], 1)[order].astype(np.float64)
    bounds = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        out[str(keys[a])] = (grd[a:b], sat[a:b])
    return out


def load_dense(path: str, dtype=np.float64) -> dict:
    """key -> array from an .npz with one array per key (predicted fields, depth-model outputs)."""
    return {k: v.astype(dtype) for k, v in read_npz(read_url(path), path).items()}
