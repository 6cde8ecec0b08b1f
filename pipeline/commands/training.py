"""`pipeline train` and `pipeline evaluate`: the viewbridge trainer and evaluators on streams."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.model_stages import models, stream_fields
from pipeline.settings.allocator import keep_freed_memory
from pipeline.settings.config import load_config
from pipeline.storage.dataset import Dataset, open_dataset, read_sample
from pipeline.storage.provenance import code_version, command_line, provenance
from pipeline.stream import StreamError, dist_info, open_stream, token_width
from viewbridge.evaluate import evaluate_loader, summarize
from viewbridge.model.config import ModelConfig
from viewbridge.train import TrainConfig, load_model, train


def training_fields(manifest: dict, online: bool = False) -> tuple[str, ...]:
    """What the trainer streams: the index row and every registered stage field it reads (``train``)
    that the dataset has, or (``online``) that an online backbone computes; the model stages'
    descriptions say which (pipeline.model_stages)."""
    return ("meta", *(f for f, spec in stream_fields().items()
                      if spec.train and (spec.member in manifest["fields"] or (online and spec.online_input))))


def train_config(path: str, overrides: tuple[str, ...]) -> dict:
    return load_config("train/vigor", path, overrides)


def _stream(dataset: Dataset, split: str, cfg: dict, shuffle: bool, fields: tuple[str, ...], orientation=None,
             distributed: bool = False):
    """The split's stream. ``stream.batch_size`` is the batch over all ranks: a distributed
    (training) stream reads this rank's share in batches of batch_size / world size. Training
    draws random headings; validation and evaluation (``shuffle=False``) use the frozen ones.
    ``stream.cities`` narrows every stream, ``stream.keys`` the training split only."""
    s = cfg["stream"]
    rank, world = dist_info(None, None) if distributed else (0, 1)
    if s["batch_size"] % world:
        raise StreamError(f"stream.batch_size={s['batch_size']} is the batch over all ranks and must "
                          f"divide evenly among the {world} ranks")
    return open_stream(dataset, split, fields=fields, batch_size=s["batch_size"] // world, shuffle=shuffle,
                       seed=cfg["train"]["seed"], num_workers=s["num_workers"],
                       orientation=str(orientation or s["orientation"]), shuffle_buffer=s["shuffle_buffer"],
                       decode_threads=s["decode_threads"], rank=rank, world_size=world, cities=s["cities"],
                       keys=s["keys"] if shuffle else None,
                       headings="random" if shuffle else "frozen", dequantize=s["dequantize"])


def check_inputs(manifest: dict, split: str, cfg: dict, fields: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """The fields to stream (default: :func:`training_fields`); clear errors before any work when the
    dataset or backbone is lacking."""
    source = cfg["backbone"]["source"]
    fields = fields or training_fields(manifest, online=source == "online")
    if split not in manifest["splits"]:
        raise StreamError(f"no split {split!r}; available: {', '.join(sorted(manifest['splits']))}")
    if source == "online":
        if not cfg["backbone"]["weights"]:
            raise StreamError("backbone.source=online needs a DINOv2 folder (--dinov2 PATH)")
        models.check_dinov2(cfg["backbone"]["weights"])
        online = {f: spec.online_input for f, spec in stream_fields().items() if spec.online_input}
        fields = tuple(online.get(f, f) for f in fields)
    elif source != "cached":
        raise StreamError(f"backbone.source={source!r}: expected 'cached' or 'online'")
    else:
        missing = [f for f in ("grd_dino.npy", "sat_dino.npy") if f not in manifest["fields"]]
        if missing:
            raise StreamError(f"the dataset has no cached DINOv2 features ({', '.join(missing)}); run "
                              "`pipeline prepare ... --stages dinov2 --dinov2 PATH` first, or train with "
                              "an online backbone (--dinov2 PATH)")
    return fields


def check_height_supervision(manifest: dict, cfg: dict) -> None:
    """A height loss with weight > 0 needs the pseudo-height stage: refuse instead of dropping it."""
    t = cfg["train"]
    if t["use_height_loss"] and float(t["height_weight"]) > 0 and "height.npy" not in manifest["fields"]:
        raise StreamError(f"train.height_weight={t['height_weight']} but the dataset has no pseudo-height "
                          "maps (height.npy): run `pipeline prepare ... --stages height --depth-model PATH`, "
                          "or train without them (--set train.use_height_loss=false)")


def model_inputs(dataset: Dataset, split: str, cfg: dict, shuffle: bool, fields, orientation=None,
                 distributed: bool = False):
    """The stream the model reads: cached tokens, or images turned into tokens by the online backbone."""
    loader = _stream(dataset, split, cfg, shuffle, fields, orientation, distributed)
    if cfg["backbone"]["source"] != "online":
        return loader
    from pipeline.model_stages.online_backbone import OnlineFeatures

    return OnlineFeatures(loader, cfg["backbone"], "cuda" if torch.cuda.is_available() else "cpu")


def run_train(manifest_url: str, split: str, cfg: dict, out: str, log=print, allow_other_dataset: bool = False,
              approximate_roll: bool = False) -> dict:
    """Train on a split. Random headings (``stream.orientation`` other than known) roll the panorama's
    pixels before DINOv2, as FG2 trains, so they need the online backbone; rolling cached token columns
    is refused unless ``approximate_roll``. The checkpoint records which (``train_config.roll``)."""
    keep_freed_memory()
    roll = roll_method(cfg["stream"]["orientation"], cfg, approximate_roll)
    dataset = open_dataset(manifest_url)  # read once; every stream below reuses it
    fields = check_inputs(dataset.manifest, split, cfg)
    check_height_supervision(dataset.manifest, cfg)
    tc = TrainConfig(**cfg["train"], known_orientation=cfg["stream"]["orientation"] == "known", roll=roll)
    loader = model_inputs(dataset, split, cfg, True, fields, distributed=True)
    feature_dim = cfg["model"]["feature_dim"]
    if feature_dim == "auto":
        feature_dim = loader.feature_dim if cfg["backbone"]["source"] == "online" else token_width(dataset)
    tc = replace(tc, model=ModelConfig.from_section(cfg["model"], feature_dim))
    val_split = cfg["stream"]["val_split"]
    if val_split == "auto":
        val_split = split.replace("/train", "/val")
    val = model_inputs(dataset, val_split, cfg, False, fields) if val_split not in (split, "none") else None
    return train(tc, loader, out, val, log=log, dataset={"url": manifest_url, "sha256": dataset.sha256},
                 allow_other_dataset=allow_other_dataset,
                 run_config={"manifest": manifest_url, "split": split, "code_version": code_version(),
                             "command": command_line(), **cfg})


def roll_method(orientation: str, cfg: dict, approximate_roll: bool) -> str:
    """How a rotated run (training or evaluation) turns the panorama: ``none`` (known), ``pixel``
    (DINOv2 runs on the pixel-rolled panorama, as the paper and FG2) or ``token-roll`` (cached token
    columns, an approximation allowed only with ``approximate_roll``)."""
    if orientation == "known":
        return "none"
    if cfg["backbone"]["source"] == "online":
        return "pixel"
    if not approximate_roll:
        raise StreamError(f"orientation {orientation}: the paper rolls the panorama's pixels before DINOv2, so this "
                          "run needs the backbone's weights (--dinov2 DIR). Rolling the cached token "
                          "columns instead is an approximation: pass --approximate-roll to accept it (rows "
                          "are then marked token-roll)")
    return "token-roll"


def run_evaluate(source: str | Dataset, split: str, checkpoint: str, orientation: str, ransac: bool,
                 cfg: dict, out_dir: str | None, approximate_roll: bool = False) -> tuple[dict, list[dict]]:
    keep_freed_memory()
    roll = roll_method(orientation, cfg, approximate_roll)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, _ = load_model(checkpoint, device)
    dataset = open_dataset(source)
    fields = check_inputs(dataset.manifest, split, cfg, ("grd_dino", "sat_dino", "meta"))
    loader = model_inputs(dataset, split, cfg, False, fields, orientation)
    records = evaluate_loader(model, loader, device, use_ransac=ransac, known_orientation=orientation == "known")
    for r in records:
        r["roll"] = roll
    summary = {"split": split, "orientation": orientation, "ransac": ransac, "roll": roll, **summarize(records)}
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        name = f"{split.replace('/', '_')}_{orientation}{'_ransac' if ransac else ''}"
        pq.write_table(pa.Table.from_pylist(records), Path(out_dir) / f"{name}.parquet")
    return summary, records


RESULT_COLUMNS = ("split", "orientation", "ransac", "solver", "roll", "n", "loc_fg2_mean_m", "loc_fg2_median_m",
                  "loc_mean_m", "loc_median_m", "ori_mean_deg", "ori_median_deg",  # FG2's |t_hat - t|, ours |c_hat - c|
                  "checkpoint_sha256", "dataset", "dataset_sha256", "code_version", "command")  # what made the row


def evaluate_protocols(source: str | Dataset, splits: tuple[str, ...], checkpoint: str, orientations: tuple[str, ...],
                       ransac: bool, cfg: dict, out_dir: str | None, approximate_roll: bool = False) -> list[dict]:
    """One summary row per (split, orientation, RANSAC off / on); the first protocol's samples drawn
    into ``out_dir/samples.png``."""
    dataset = open_dataset(source)  # read once for every protocol
    made_by = {**provenance(checkpoint=checkpoint), "dataset": dataset.url, "dataset_sha256": dataset.sha256}
    rows = []
    for split in splits:
        for orientation in orientations:
            for use_ransac in ((False, True) if ransac else (False,)):
                summary, records = run_evaluate(dataset, split, checkpoint, orientation, use_ransac, cfg,
                                                out_dir, approximate_roll)
                rows.append({**summary, **made_by})
                if out_dir and len(rows) == 1:
                    plot_samples(records, dataset, f"{out_dir}/samples.png")
    return rows


def write_results_csv(path: str, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def format_results(rows: list[dict]) -> str:
    """The layout of the paper's Tab. 1-2: localization (m) and orientation (deg), mean / median."""
    lines = [f"{'split':<18} {'orient.':<8} {'RANSAC':<6} {'solver':<6} {'roll':<10} {'n':>5} | {'loc mean':>8} "
             f"{'median':>7} | {'camera':>6} {'median':>6} | {'ori mean':>8} {'median':>7} | {'centre':>6}"]
    for r in rows:
        given = r["solver"] == "given"
        ori = ("       -", "      -") if given else (f"{r['ori_mean_deg']:8.2f}", f"{r['ori_median_deg']:7.2f}")
        lines.append(f"{r['split']:<18} {r['orientation']:<8} {'yes' if r['ransac'] else 'no':<6} {r['solver']:<6} "
                     f"{r['roll']:<10} {r['n']:>5} | {r['loc_fg2_mean_m']:8.2f} {r['loc_fg2_median_m']:7.2f} | "
                     f"{r['loc_mean_m']:6.2f} {r['loc_median_m']:6.2f} | {ori[0]} {ori[1]} | {r['centre_mean_m']:6.2f}")
    lines.append("loc: FG2's error |t_hat - t| (the paper's tables come from FG2's code); camera: ours, |c_hat - c|; "
                 "equal when the heading is given")
    lines.append("centre: mean error of predicting the crop centre (a reference, not a method)")
    lines.append("solver given: the true heading was given (translation only); roll token-roll: cached token "
                 "columns rolled, an approximation of the paper's pixel roll; rotated headings are frozen per key")
    return "\n".join(lines)


def plot_samples(records: list[dict], dataset: Dataset, png: str, count: int = 4) -> None:
    """Satellite crops with the true (green) and predicted (red) camera and heading."""
    import cv2


    tiles = []
    shards = dataset.shards_of([r["key"] for r in records[:count]])
    for r in records[:count]:
        sample = read_sample(dataset, r["key"], shards[r["key"]])
        meta = sample["json"]
        sat = next(v for k, v in sample.items() if k.startswith("sat.")).copy()
        size, gsd = meta["sat_size"], meta["gsd"]
        for (e, n, yaw), colour in (((r["true_east"], r["true_north"], r["true_yaw"]), (0, 200, 0)),
                                    ((r["pred_east"], r["pred_north"], r["pred_yaw"]), (0, 0, 255))):
            x, y = int(size / 2 + e / gsd), int(size / 2 - n / gsd)
            tip = (int(x + 25 * np.sin(np.radians(yaw))), int(y - 25 * np.cos(np.radians(yaw))))
            cv2.circle(sat, (x, y), 5, colour, -1)
            cv2.arrowedLine(sat, (x, y), tip, colour, 2, tipLength=0.3)
        cv2.putText(sat, f"{r['loc_err_m']:.1f} m", (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        tiles.append(sat)
    if tiles:
        cv2.imwrite(png, np.concatenate(tiles, axis=1))
