"""`pipeline evaluate-matches`: score predicted matches against a CVFM dataset."""

from __future__ import annotations

import csv
import io
from dataclasses import replace

from pipeline.stages.cvfm import decode_field
from pipeline.storage.dataset import Dataset, open_dataset
from pipeline.storage.match_files import load_dense, load_predictions
from pipeline.storage.members import decode_member
from pipeline.storage.provenance import provenance
from pipeline.storage.remote import file_digest
from pipeline.storage.shards import iter_samples
from viewbridge.errors import UserError
from viewbridge.metrics import MatchScore, cvfm_scores, dense_scores

TOPK_TABLE = tuple(range(10, 101, 10))


class EvaluationError(UserError):
    pass


def load_fields(source: str | Dataset) -> tuple[dict, Dataset]:
    """(key -> (field_xy, valid, (W, H)), the dataset) for every pair of a CVFM dataset."""
    dataset = open_dataset(source)
    if not dataset.description.correspondence:
        raise EvaluationError(f"{dataset.url}: a {dataset.kind!r} dataset, not CVFM "
                              "(build one with `pipeline build-cvfm`)")
    pairs = {}
    for shard in dataset.manifest["shards"]:
        data = dataset.read_shard(shard)
        for key, members in iter_samples(io.BytesIO(data), select={"json", "cvfm.npz"}.__contains__):
            meta = decode_member("json", members["json"])
            field, valid = decode_field(decode_member("cvfm.npz", members["cvfm.npz"]))
            pairs[key] = (field, valid, (meta["pano_width"], meta["pano_height"]))
    return pairs, dataset


def labelled(spec: str) -> tuple[str, str]:
    """(method label, path) of ``LABEL=PATH`` or ``PATH`` (labelled by its file name's stem)."""
    label, sep, path = spec.partition("=")
    if sep and label and "/" not in label and ":" not in label:
        return label, path
    return spec.rsplit("/", 1)[-1].split(".")[0], spec


def evaluate(source: str | Dataset, matches: tuple[str, ...] = (), dense: tuple[str, ...] = (),
             n_values: tuple[int, ...] = (30,)) -> tuple[list[MatchScore], dict]:
    """Scores of each labelled prediction file (``LABEL=PATH`` or ``PATH``), sparse and dense."""
    pairs, dataset = load_fields(source)
    info = {"pairs": len(pairs), "gsd": dataset.manifest["config"]["sat"]["gsd"], "unknown_keys": {},
            "dataset": dataset.url, "dataset_sha256": dataset.sha256, "sources": {},
            "pairs_without_predictions": {}}

    def load(spec: str, loader) -> tuple[str, str, dict]:
        label, path = labelled(spec)
        predicted = loader(path)
        info["unknown_keys"][label] = sorted(set(predicted) - set(pairs))
        info["pairs_without_predictions"][label] = len(set(pairs) - set(predicted))
        info["sources"][label] = path
        return label, path, predicted

    scores = []
    for spec in matches:
        label, _, predictions = load(spec, load_predictions)
        scores += [replace(cvfm_scores(pairs, predictions, n), method=label) for n in n_values]
    for spec in dense:
        label, path, fields = load(spec, load_dense)
        try:
            scores.append(replace(dense_scores(pairs, fields), method=label))
        except ValueError as err:
            raise EvaluationError(f"{path}: {err}") from None
    return scores, info


def format_table(scores: list[MatchScore], info: dict) -> str:
    lines = [f"CVFM matching on the satellite image (1 px = {info['gsd']} m), {info['pairs']} pairs",
             f"{'method':<16} {'N_mch':>6} {'<=5px':>7} {'<=10px':>7} {'<=15px':>7} {'Valid':>6} {'recall15':>8}"]
    for s in scores:
        n = "dense" if s.n_matches < 0 else str(s.n_matches)
        recall = "" if s.recall_15px is None else f"{s.recall_15px:7.1f}%"
        lines.append(f"{s.method:<16} {n:>6} {s.pct_5px:6.1f}% {s.pct_10px:6.1f}% {s.pct_15px:6.1f}% "
                     f"{s.valid:6.3f} {recall:>8}")
    if any(s.n_matches < 0 for s in scores):
        lines.append("dense: percentages are a precision over the predicted correspondences; recall15 is over "
                     "the valid ground-truth pixels")
    for label, missing in info["pairs_without_predictions"].items():
        if missing:
            lines.append(f"{label}: {missing} pairs have no predictions (counted as incorrect)")
    for label, unknown in info["unknown_keys"].items():
        if unknown:
            lines.append(f"{label}: {len(unknown)} predicted keys are not CVFM pairs (ignored)")
    return "\n".join(lines)


def write_csv(path: str, scores: list[MatchScore], info: dict) -> None:
    """The table's rows, each with what made it: the predictions file's sha256 (``--matches`` /
    ``--dense``), the CVFM dataset's manifest and sha256, the code version and the command line."""
    fields = ["method", "n_matches", "pct_5px", "pct_10px", "pct_15px", "valid", "recall_15px", "predictions",
              "predictions_sha256", "dataset", "dataset_sha256", "code_version", "command"]
    made_by = {**provenance(), "dataset": info["dataset"], "dataset_sha256": info["dataset_sha256"]}
    digests = {label: file_digest(path)[1] for label, path in info["sources"].items()}  # once a file, not a row
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for s in scores:
            row = {k: ("" if v is None else round(v, 4) if isinstance(v, float) else v) for k, v in s.row().items()}
            writer.writerow({**row, **made_by, "predictions_sha256": digests.get(s.method, "")})
