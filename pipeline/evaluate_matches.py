"""`pipeline evaluate-matches`: score predicted matches against a CVFM dataset."""

from __future__ import annotations

import csv
import io

import fsspec
import numpy as np

from pipeline.codecs import decode_member
from pipeline.manifest import load_manifest, shard_url
from pipeline.remote import fetch_verified, read_parquet
from pipeline.shards import iter_samples
from pipeline.stages.cvfm import decode_field
from viewbridge.metrics import MatchScore, cvfm_scores, dense_scores

COLUMNS = ("key", "rank", "grd_x", "grd_y", "sat_x", "sat_y", "score")
TOPK_TABLE = tuple(range(10, 101, 10))


class EvaluationError(ValueError):
    pass


def load_fields(manifest_url: str) -> tuple[dict, dict]:
    """(key -> (field_xy, valid, (W, H)), manifest) for every pair of a CVFM dataset."""
    manifest = load_manifest(manifest_url)
    if manifest["dataset"] != "cvfm":
        raise EvaluationError(f"{manifest_url}: a {manifest['dataset']!r} dataset, not CVFM "
                              "(build one with `pipeline build-cvfm`)")
    pairs = {}
    for shard in manifest["shards"]:
        data = fetch_verified(shard_url(manifest_url, shard["url"]), shard["sha256"], shard["bytes"])
        for key, members in iter_samples(io.BytesIO(data), select={"json", "cvfm.npz"}.__contains__):
            meta = decode_member("json", members["json"])
            field, valid = decode_field(decode_member("cvfm.npz", members["cvfm.npz"]))
            pairs[key] = (field, valid, (meta["pano_width"], meta["pano_height"]))
    return pairs, manifest


def load_predictions(path: str) -> dict:
    """key -> (grd_xy, sat_xy) sorted by rank, from Parquet with the documented columns."""
    table = read_parquet(path)
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise EvaluationError(f"{path}: missing column(s) {', '.join(missing)}; expected "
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


def load_dense(path: str) -> dict:
    """key -> predicted field (h, w, 2) from an .npz with one array per key."""
    with fsspec.open(path, "rb") as f, np.load(io.BytesIO(f.read()), allow_pickle=False) as z:
        return {k: z[k].astype(np.float64) for k in z.files}


def evaluate(manifest_url: str, matches: str | None = None, dense: str | None = None,
             n_values: tuple[int, ...] = (30,)) -> tuple[list[MatchScore], dict]:
    pairs, manifest = load_fields(manifest_url)
    info = {"pairs": len(pairs), "gsd": manifest["config"]["sat"]["gsd"]}
    if dense:
        return [dense_scores(pairs, load_dense(dense))], info
    predictions = load_predictions(matches)
    info["unknown_keys"] = sorted(set(predictions) - set(pairs))
    info["pairs_without_predictions"] = len(set(pairs) - set(predictions))
    return [cvfm_scores(pairs, predictions, n) for n in n_values], info


def format_table(scores: list[MatchScore], info: dict) -> str:
    lines = [f"CVFM matching on the satellite image (1 px = {info['gsd']} m), {info['pairs']} pairs",
             f"{'N_mch':>6} {'<=5px':>7} {'<=10px':>7} {'<=15px':>7} {'Valid':>6}"]
    for s in scores:
        n = "dense" if s.n_matches < 0 else str(s.n_matches)
        lines.append(f"{n:>6} {s.pct_5px:6.1f}% {s.pct_10px:6.1f}% {s.pct_15px:6.1f}% {s.valid:6.3f}")
    if info.get("pairs_without_predictions"):
        lines.append(f"{info['pairs_without_predictions']} pairs have no predictions (counted as incorrect)")
    if info.get("unknown_keys"):
        lines.append(f"{len(info['unknown_keys'])} predicted keys are not CVFM pairs (ignored)")
    return "\n".join(lines)


def write_csv(path: str, scores: list[MatchScore]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["n_matches", "pct_5px", "pct_10px", "pct_15px", "valid"])
        writer.writeheader()
        for s in scores:
            writer.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in s.row().items()})
