"""The trainer: AdamW on streamed batches, exact resume, DDP, AMP, logs and a loss plot.

Loaders are duck-typed (iterable of batch dicts with ``set_epoch``, ``state_dict`` and
``load_state_dict``), so this module needs nothing from the data pipeline.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from viewbridge.batch import batch_to
from viewbridge.checkpoint import CheckpointError, load_checkpoint
from viewbridge.checkpoint import save_checkpoint as write_checkpoint
from viewbridge.errors import UserError
from viewbridge.evaluate import evaluate_loader
from viewbridge.losses import height_loss, matching_loss, vce_loss
from viewbridge.model.config import ModelConfig
from viewbridge.model.viewbridge import ViewBridge


class TrainConfigError(UserError):
    pass


@dataclass
class TrainConfig:
    epochs: int = 100
    lr: float = 1e-4
    lr_schedule: str = "constant"  # constant | cosine (linear warm-up, then cosine decay to 0 at max_steps)
    warmup_steps: int = 0
    weight_decay: float = 1e-2
    seed: int = 0
    vce_points: int = 100
    vce_extent_m: float = 5.0
    match_samples: int = 1024  # uniform anchors per direction (match_anchors: uniform)
    match_anchors: str = "matches"  # matches: FG2's, the sampled predicted matches | uniform: random cells
    height_k: float = 100.0
    use_height_loss: bool = True
    vce_weight: float = 1.0  # the paper sums the three losses with weight 1
    match_weight: float = 1.0
    height_weight: float = 1.0
    max_steps: int | None = None  # stop (and checkpoint) after this many steps in total
    checkpoint_every: int = 0  # steps; 0: at the end of every epoch only
    known_orientation: bool = False  # the heading is given: the pose solver fits translation only
    roll: str = "none"  # how random headings turn the panorama: none (known) | pixel (before DINOv2) | token-roll
    sat_jitter_m: float = 0.0  # centre the satellite grid up to this far from the crop centre (augmentation)
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self):
        if self.lr_schedule not in ("constant", "cosine"):
            raise TrainConfigError(f"train.lr_schedule={self.lr_schedule!r}: expected constant or cosine")
        if self.match_anchors not in ("matches", "uniform"):
            raise TrainConfigError(f"train.match_anchors={self.match_anchors!r}: expected matches or uniform")
        if self.lr_schedule == "cosine" and not self.max_steps:
            raise TrainConfigError("train.lr_schedule=cosine decays to 0 at train.max_steps: set train.max_steps")


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): a pure function of the step, so a
    resumed run follows the same schedule."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    span = max(cfg.max_steps - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(step - cfg.warmup_steps, span) / span))


def losses(model, out: dict, batch: dict, cfg: TrainConfig, generator) -> dict:
    mcfg = cfg.model
    core = model.module if hasattr(model, "module") else model
    r, t = batch["R"], batch["t"]
    vce = vce_loss(out["R"], out["t"], r, t, cfg.vce_points, cfg.vce_extent_m, generator)
    shift = batch.get("sat_shift_m")
    on_crop = None
    if shift is not None:
        half = (batch["gsd"] * batch["sat_size"])[:, None, None] / 2
        on_crop = ((core.grid_m[None] + shift[:, None]).abs() <= half).all(-1)
    anchors = (out["match_grd"], out["match_sat"]) if cfg.match_anchors == "matches" else None
    match, pairs = matching_loss(out["s_orig"], core.grid_m, r, t, mcfg.bev_n, mcfg.extent_m,
                                 cfg.match_samples, generator, on_crop, anchors)
    total = cfg.vce_weight * vce + cfg.match_weight * match
    terms = {"vce": vce, "match": match}
    if cfg.use_height_loss and "height" in batch:
        h = height_loss(out["grd_height"], batch["height"], pairs, batch["gsd"], batch["sat_size"],
                        cfg.height_k, shift)
        total, terms["height"] = total + cfg.height_weight * h, h
    terms["loss"] = total
    return terms


def jitter_satellite(batch: dict, max_m: float, generator: torch.Generator) -> dict:
    """Centre the satellite grid at a random point up to ``max_m`` (east, north) from the crop
    centre, so the same panorama is seen at many offsets. The labels follow: satellite points
    relative to the new centre are p' = p - s, so q = R p' + (t + R s)."""
    shift = ((torch.rand(batch["t"].shape[0], 2, generator=generator) * 2 - 1) * max_m).to(batch["t"].device)
    return {**batch, "t": batch["t"] + torch.einsum("bij,bj->bi", batch["R"], shift), "sat_shift_m": shift}


def train_step(model, opt, batch: dict, cfg: TrainConfig, generator: torch.Generator,
               amp: bool = False) -> dict:
    """One optimiser step on a batch already on the model's device; returns the loss terms."""
    if cfg.sat_jitter_m > 0:
        batch = jitter_satellite(batch, cfg.sat_jitter_m, generator)
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
        out = model(batch["grd_dino"], batch["sat_dino"], batch["gsd"], batch["sat_size"],
                    sample_matches=True, generator=generator,
                    known_yaw=batch["yaw"] if cfg.known_orientation else None,
                    sat_shift_m=batch.get("sat_shift_m"))
    terms = losses(model, out, batch, cfg, generator)
    opt.zero_grad(set_to_none=True)
    terms["loss"].backward()
    opt.step()
    return terms


def _distributed() -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def save_checkpoint(path: Path, model, opt, cfg: TrainConfig, epoch: int, step: int, loader,
                    generator, dataset: dict | None = None, run: dict | None = None) -> None:
    """Tensors through ``torch.save``, everything else as JSON (viewbridge.checkpoint); ``run``: what
    made the run (its command, code version and resolved config)."""
    core = model.module if hasattr(model, "module") else model
    tensors = {"model": core.state_dict(), "optimizer": opt.state_dict(), "generator": generator.get_state(),
               "torch_rng": torch.get_rng_state()}
    meta = {"epoch": epoch, "step": step, "stream": loader.state_dict(), "model_config": asdict(cfg.model),
            "model_hash": cfg.model.hash(), "train_config": {k: v for k, v in asdict(cfg).items() if k != "model"},
            "dataset": dataset or {}, "run": run or {}}
    write_checkpoint(path, tensors, meta)


def load_model(path: str | Path, device: str = "cpu") -> tuple[ViewBridge, ModelConfig]:
    """A trained model from a checkpoint, with the config it was trained with."""
    tensors, meta = load_checkpoint(path, device)
    try:
        cfg = ModelConfig.from_checkpoint(meta["model_config"])
        model = ViewBridge(cfg).to(device)
        model.load_state_dict(tensors["model"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise CheckpointError(f"{path}: its model does not load ({str(err).splitlines()[0][:160]})") from None
    return model.eval(), cfg


def check_same_dataset(path: Path, meta: dict, dataset: dict | None, allow_other: bool) -> None:
    """Refuse to resume a run on another dataset than the one it was trained on, unless allowed."""
    before, now = meta.get("dataset") or {}, dataset or {}
    if allow_other or not before.get("sha256") or not now.get("sha256") or before["sha256"] == now["sha256"]:
        return
    raise CheckpointError(f"{path}: this run was trained on {before.get('url')} (manifest sha256 "
                          f"{before['sha256'][:12]}), not on {now.get('url')} ({now['sha256'][:12]}); use another "
                          "--out, or pass --allow-other-dataset to go on training on this one")


def train(cfg: TrainConfig, loader, out_dir: str | Path, val_loader=None, device: str | None = None,
          log=print, dataset: dict | None = None, allow_other_dataset: bool = False,
          run_config: dict | None = None) -> dict:
    """Train (or resume from ``out_dir/last.pt``) and return the final metrics. ``dataset``: the
    manifest's ``url`` and ``sha256``, recorded in every checkpoint and checked on resume;
    ``run_config`` is written to ``out_dir/config.json`` once the resume checks have passed, and into
    every checkpoint (``run``)."""
    out = Path(out_dir)
    rank, world = _distributed()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = ViewBridge(cfg.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed + rank)
    epoch, step = 0, 0
    ckpt_path = out / "last.pt"
    if ckpt_path.exists():
        ckpt, meta = load_checkpoint(ckpt_path, device)
        if meta.get("model_hash") != cfg.model.hash():
            raise CheckpointError(f"{ckpt_path}: made with another model config "
                                  f"({meta.get('model_config')}); use another --out or the same config")
        check_same_dataset(ckpt_path, meta, dataset, allow_other_dataset)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        generator.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        epoch, step = meta["epoch"], meta["step"]
        loader.load_state_dict(meta["stream"])
        log(f"resumed from {ckpt_path}: epoch {epoch}, step {step}")
    else:
        loader.set_epoch(epoch)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model)
    out.mkdir(parents=True, exist_ok=True)
    if run_config is not None and rank == 0:
        (out / "config.json").write_text(json.dumps(run_config, indent=1))
    amp = device.startswith("cuda")
    log_file = out / "train_log.csv"
    fields = ["step", "epoch", "loss", "vce", "match", "height", "lr", "seconds"]
    if rank == 0 and not log_file.exists():
        with open(log_file, "w", newline="") as f:
            csv.writer(f).writerow(fields)
    start = time.perf_counter()
    metrics = {}
    while epoch < cfg.epochs:
        model.train()
        for batch in loader:
            lr = learning_rate(cfg, step)
            for group in opt.param_groups:
                group["lr"] = lr
            terms = train_step(model, opt, batch_to(batch, device), cfg, generator, amp)
            step += 1
            if rank == 0:
                with open(log_file, "a", newline="") as f:
                    csv.writer(f).writerow([step, epoch] + [f"{terms[k].item():.5f}" if k in terms else ""
                                                            for k in fields[2:6]]
                                           + [lr, f"{time.perf_counter() - start:.1f}"])
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and rank == 0:
                save_checkpoint(ckpt_path, model, opt, cfg, epoch, step, loader, generator, dataset, run_config)
            if cfg.max_steps and step >= cfg.max_steps:
                if rank == 0:
                    save_checkpoint(ckpt_path, model, opt, cfg, epoch, step, loader, generator, dataset, run_config)
                return _finish(out, metrics, rank)
        epoch += 1
        loader.set_epoch(epoch)
        if rank == 0:
            save_checkpoint(ckpt_path, model, opt, cfg, epoch, step, loader, generator, dataset, run_config)
        if val_loader is not None and rank == 0:
            core = model.module if hasattr(model, "module") else model
            records = evaluate_loader(core, val_loader, device, known_orientation=cfg.known_orientation)
            metrics = {"epoch": epoch, "step": step,
                       "val_loc_mean_m": float(np.mean([r["loc_err_m"] for r in records])),
                       "val_loc_median_m": float(np.median([r["loc_err_m"] for r in records]))}
            _append_csv(out / "val_log.csv", metrics)
            log(f"epoch {epoch}: step {step}, val mean {metrics['val_loc_mean_m']:.2f} m")
    return _finish(out, metrics, rank)


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _finish(out: Path, metrics: dict, rank: int) -> dict:
    if rank == 0:
        plot_losses(out / "train_log.csv", out / "loss.png")
    return metrics


def plot_losses(log_csv: Path, png: Path, width: int = 900, height: int = 420) -> None:
    """A loss-per-step plot (drawn with OpenCV: no plotting dependency)."""
    import cv2

    rows = list(csv.DictReader(open(log_csv)))
    if not rows:
        return
    canvas = np.full((height, width, 3), 255, np.uint8)
    colours = {"loss": (0, 0, 0), "vce": (200, 80, 0), "match": (0, 140, 0), "height": (0, 0, 200)}
    margin = 50
    steps = np.array([float(r["step"]) for r in rows])
    values = {k: np.array([float(r[k]) for r in rows if r[k]]) for k in colours if rows[0][k]}
    top = max(float(v.max()) for v in values.values()) or 1.0
    for i, (name, v) in enumerate(values.items()):
        xs = margin + (steps[: len(v)] - steps[0]) / max(steps[-1] - steps[0], 1) * (width - 2 * margin)
        ys = height - margin - v / top * (height - 2 * margin)
        pts = np.stack([xs, ys], 1).astype(np.int32)
        cv2.polylines(canvas, [pts], False, colours[name], 2, cv2.LINE_AA)
        cv2.putText(canvas, f"{name} {v[-1]:.3f}", (margin + 150 * i, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    colours[name], 1, cv2.LINE_AA)
    cv2.rectangle(canvas, (margin, margin), (width - margin, height - margin), (150, 150, 150), 1)
    cv2.putText(canvas, f"step {int(steps[0])}..{int(steps[-1])}   max {top:.2f}",
                (margin, height - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.imwrite(str(png), canvas)

