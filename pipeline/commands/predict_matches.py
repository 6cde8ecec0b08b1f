"""`pipeline predict-matches`: a trained checkpoint's matches on CVFM pairs, sparse or dense.

Sparse: per pair the top-N refined BEV matches (viewbridge.matches), as the Parquet that
`pipeline evaluate-matches --matches` reads. Dense: ground depth (Depth Anything V2 on the stored
panorama, or a given ``--ground-depth`` file of its outputs), its scale from the top-30 matches, every
depth-grid pixel projected with the predicted pose (viewbridge.dense_matching), as the .npz that
`evaluate-matches --dense` reads. Inputs are checked before any work. The pose comes from the
model's solver as in evaluation: north-aligned pairs are given their heading when the checkpoint's
``model.known_yaw`` is ``given``; with ``solve`` (the paper config) the full pose is solved.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from pipeline.model_stages import models
from pipeline.model_stages.online_backbone import image_tokens
from pipeline.stages.height import inverse_depth
from pipeline.storage.atomic import atomic_write
from pipeline.storage.dataset import Dataset, open_dataset
from pipeline.storage.match_files import COLUMNS, load_dense
from pipeline.stream import open_stream, token_width
from viewbridge import dense_matching, matches
from viewbridge.batch import batch_to
from viewbridge.errors import UserError
from viewbridge.model.config import ModelConfig
from viewbridge.train import load_model

META_COLUMNS = ("key", "pano_width", "pano_height", "sat_size", "gsd", "depth_height", "depth_width")


class PredictionError(UserError):
    pass


@dataclass(frozen=True, kw_only=True)
class PredictOptions:
    n_matches: int = 30
    policy: str = "all"  # viewbridge.matches.POLICIES
    ransac: bool = False
    keys: tuple[str, ...] = ()  # empty: every pair
    dinov2: str | None = None  # online backbone folder; None: the dataset's cached tokens
    dense: bool = False
    depth_model: str | None = None  # Depth Anything V2 folder run on the stored panoramas
    ground_depth: str | None = None  # .npz of depth-model outputs per key (instead of depth_model)
    depth_convention: str = "auto"  # auto | disparity | depth
    scale_matches: int = 30
    max_depth_m: float = dense_matching.MAX_DEPTH_M
    batch_size: int = 4
    seed: int = 0


@dataclass
class Plan:
    """What :func:`check_inputs` resolved: pairs to predict, stream fields, the depth convention."""
    dataset: Dataset
    keys: list[str]
    meta: dict[str, dict]
    fields: tuple[str, ...]
    convention: str
    backbone: dict  # the dataset's dinov2 section: the input sizes the online backbone uses


def check_inputs(manifest_url: str, model_cfg: ModelConfig, opts: PredictOptions) -> Plan:
    """Clear errors before any work: not CVFM, unknown keys, no features, another feature width,
    no images for an online backbone or a depth model, no depth for dense maps."""
    dataset = open_dataset(manifest_url)
    manifest = dataset.manifest
    if not dataset.description.correspondence:
        raise PredictionError(f"{manifest_url}: a {manifest['dataset']!r} dataset, not CVFM (build one with "
                              "`pipeline build-cvfm --stages images,dinov2 --dinov2 DIR`)")
    if opts.policy not in matches.POLICIES:
        raise PredictionError(f"--per-ground-cell {opts.policy!r}: expected one of {', '.join(matches.POLICIES)}")
    index = dataset.table("index", columns=list(META_COLUMNS)).to_pylist()
    meta = {r["key"]: r for r in index}
    unknown = sorted(set(opts.keys) - set(meta))
    if unknown:
        raise PredictionError(f"{manifest_url}: no CVFM pair {', '.join(unknown[:5])}"
                              f"{' ...' if len(unknown) > 5 else ''} (keys are <City>_<panoid>; see index.parquet)")
    has_images = "pano.jpg" in manifest["fields"] and any(f.startswith("sat.") for f in manifest["fields"])
    if opts.dinov2:
        width = int(models.check_dinov2(opts.dinov2)["hidden_size"])
        if not has_images:
            raise PredictionError(f"{manifest_url}: built with --fields-only, so there are no images for the "
                                  "online backbone (--dinov2); rebuild with images")
        fields = ["pano", "sat", "meta"]
    else:
        if not dataset.has("grd_dino.npy"):
            raise PredictionError(f"{manifest_url}: the CVFM dataset has no cached DINOv2 features; build it with "
                                  "`pipeline build-cvfm ... --stages images,dinov2 --dinov2 DIR`, or pass "
                                  "--dinov2 DIR to compute them here")
        width = token_width(dataset)
        fields = ["grd_dino", "sat_dino", "meta"]
    if width != model_cfg.feature_dim:
        raise PredictionError(f"the checkpoint reads {model_cfg.feature_dim}-channel features but the features "
                              f"here have {width} channels: use the backbone the model was trained with")
    convention = "none"
    if opts.dense:
        convention = check_depth_source(opts, has_images)
        if opts.depth_model and "pano" not in fields:
            fields.insert(0, "pano")
    keys = sorted(opts.keys) if opts.keys else sorted(meta)
    return Plan(dataset, keys, meta, tuple(fields), convention, manifest["config"]["dinov2"])


def check_depth_source(opts: PredictOptions, has_images: bool) -> str:
    """The depth convention of the dense path's depth source (checked)."""
    if bool(opts.depth_model) == bool(opts.ground_depth):
        raise PredictionError("--dense needs exactly one depth source: --depth-model DIR (Depth Anything V2) or "
                              "--ground-depth NPZ (its outputs per key)")
    convention = opts.depth_convention
    if opts.depth_model:
        cfg = models.check_depth_anything(opts.depth_model)
        if not has_images:
            raise PredictionError("--depth-model runs on the stored panoramas, and this CVFM dataset was built "
                                  "--fields-only; rebuild with images or pass --ground-depth")
        if convention == "auto":
            convention = "depth" if cfg.get("depth_estimation_type") == "metric" else "disparity"
    elif convention == "auto":
        convention = "disparity"  # Depth Anything V2's relative models
    if convention not in dense_matching.CONVENTIONS:
        raise PredictionError(f"--depth-convention {convention!r}: expected auto, disparity or depth")
    return convention


def on_depth_grid(values: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """A depth model's output over the whole stored panorama, averaged onto the pair's depth grid."""
    values = np.asarray(values, np.float32)
    if values.ndim != 2:
        raise PredictionError(f"ground depth of shape {values.shape}: expected one (h, w) map per key")
    if values.shape == tuple(grid_hw):
        return values
    return cv2.resize(values, (grid_hw[1], grid_hw[0]), interpolation=cv2.INTER_AREA)


def predict(manifest_url: str, checkpoint: str, opts: PredictOptions, progress: bool = True):
    """(sparse rows, dense fields {key: (h, w, 2)} or None, summary) for the planned pairs."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, model_cfg = load_model(checkpoint, device)
    plan = check_inputs(manifest_url, model_cfg, opts)
    wanted = set(plan.keys)
    given_depth = load_dense(opts.ground_depth, np.float32) if opts.ground_depth else None
    if given_depth is not None and (absent := sorted(wanted - set(given_depth))):
        raise PredictionError(f"{opts.ground_depth}: no ground depth for {len(absent)} pair(s), e.g. {absent[0]}")
    depth_model = models.load_depth_anything(opts.depth_model, device, "float32") if opts.depth_model else None
    backbone = models.load_dinov2(opts.dinov2, device, "float32") if opts.dinov2 else None
    stream = open_stream(plan.dataset, "all", fields=plan.fields, batch_size=opts.batch_size, shuffle=False,
                         orientation="known", headings="frozen")
    generator = torch.Generator().manual_seed(opts.seed)
    rows, dense, scales = [], ({} if opts.dense else None), []
    with tqdm(total=len(wanted), unit="pair", desc="predict", disable=not progress) as bar, torch.no_grad():
        for batch in stream:
            chosen = [i for i, key in enumerate(batch["key"]) if key in wanted and not bool(batch["is_pad"][i])]
            if not chosen:
                continue
            tensors = batch_to({k: v for k, v in batch.items() if torch.is_tensor(v)}, device)
            if backbone is not None:
                tensors.update(image_tokens(backbone, tensors, plan.backbone))
            out = model(tensors["grd_dino"], tensors["sat_dino"], tensors["gsd"], tensors["sat_size"],
                        use_ransac=opts.ransac, generator=generator, known_yaw=tensors["yaw"])
            probs, heights = out["probs"].float().cpu().numpy(), out["grd_height"].float().cpu().numpy()
            r_all, t_all = out["R"].float().cpu().numpy(), out["t"].float().cpu().numpy()
            depth_out = None
            if depth_model is not None:
                images = [np.ascontiguousarray(batch["pano"][i].numpy()[..., ::-1]) for i in chosen]
                depth_out = dict(zip(chosen, inverse_depth(depth_model, images, device, "float32"), strict=True))
            ranked = max(opts.n_matches, opts.scale_matches if dense is not None else 0)
            for i in chosen:
                key = batch["key"][i]
                m = plan.meta[key]
                top = matches.top_matches(probs[i], ranked, opts.policy)  # best first: a prefix is the top-k
                rows += sparse_rows(key, [a[:opts.n_matches] for a in top], heights[i], model_cfg, m)
                if dense is not None:
                    raw = given_depth[key] if given_depth is not None else depth_out[i]
                    dense[key], scale = dense_prediction(raw, [a[:opts.scale_matches] for a in top], heights[i],
                                                         r_all[i], t_all[i], model_cfg, m, opts, plan.convention)
                    scales.append(scale)
                bar.update(1)
    summary = {"pairs": len(wanted), "rows": len(rows), "policy": opts.policy, "ransac": opts.ransac,
               "solver": model_cfg.known_yaw, "checkpoint": checkpoint}
    if dense is not None:
        summary.update(convention=plan.convention, median_scale=float(np.nanmedian(scales)) if scales else None,
                       dense_predictions=int(sum(np.isfinite(f).all(-1).sum() for f in dense.values())))
    return rows, dense, summary


def sparse_rows(key: str, top: list[np.ndarray], heights: np.ndarray, cfg: ModelConfig, meta: dict) -> list[dict]:
    """The Parquet rows of one pair's ranked matches ``top`` = (ground cells, satellite cells, scores)."""
    ground, sat_cell, score = top
    grd_xy, sat_xy = matches.pixel_pairs(ground, sat_cell, heights, cfg.bev_n, cfg.extent_m,
                                         (meta["pano_width"], meta["pano_height"]), meta["sat_size"], meta["gsd"])
    return [{"key": key, "rank": k, "grd_x": float(g[0]), "grd_y": float(g[1]), "sat_x": float(s[0]),
             "sat_y": float(s[1]), "score": float(v)}
            for k, (g, s, v) in enumerate(zip(grd_xy, sat_xy, score, strict=True))]


def dense_prediction(raw_depth: np.ndarray, top: list[np.ndarray], heights: np.ndarray, r: np.ndarray, t: np.ndarray,
                     cfg: ModelConfig, meta: dict, opts: PredictOptions, convention: str) -> tuple[np.ndarray, float]:
    """(h, w, 2) field of one pair and the depth scale (metres per unit) fitted to its ranked
    matches ``top`` (the top-30)."""
    pano_wh = (meta["pano_width"], meta["pano_height"])
    grid_hw = (meta["depth_height"], meta["depth_width"])
    depth_rel = dense_matching.relative_depth(on_depth_grid(raw_depth, grid_hw), convention)
    ground, sat_cell, _ = top
    grd_xy, _ = matches.pixel_pairs(ground, sat_cell, heights, cfg.bev_n, cfg.extent_m, pano_wh,
                                    meta["sat_size"], meta["gsd"])
    points = matches.lifted_ground_points(ground, heights, cfg.bev_n, cfg.extent_m)
    scale = dense_matching.fit_scale(points, grd_xy, depth_rel, pano_wh)
    field = dense_matching.dense_field(depth_rel, scale, r, t, pano_wh, meta["sat_size"], meta["gsd"],
                                       opts.max_depth_m)
    return field, scale


def write_sparse(path: str, rows: list[dict], summary: dict) -> None:
    """The sparse matches as Parquet (documented columns; the run's settings in the schema metadata)."""
    columns = {c: [r[c] for r in rows] for c in COLUMNS}
    table = pa.table(columns, schema=pa.schema([("key", pa.string()), ("rank", pa.int32()),
                                                *[(c, pa.float32()) for c in COLUMNS[2:]]]))
    table = table.replace_schema_metadata({b"viewbridge": repr(summary).encode()})
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def write_dense(path: str, fields: dict[str, np.ndarray]) -> None:
    """One (h, w, 2) float32 field per key, NaN where nothing was predicted."""
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, **fields))
