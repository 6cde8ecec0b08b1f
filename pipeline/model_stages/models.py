"""Loading the frozen models the prepare stages run, from local Hugging Face folders.

Nothing is downloaded: a weights folder must hold ``config.json`` and ``model.safetensors`` (or
``pytorch_model.bin``) as written by ``save_pretrained``. ``make_tiny_models`` writes tiny
random-initialised models of the real classes, so the real loading code runs in tests.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import torch

from viewbridge.errors import UserError

WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
DINOV2_TYPES = {"dinov2": "Dinov2Model", "dinov2_with_registers": "Dinov2WithRegistersModel"}


class ModelError(UserError):
    """A weights folder is missing, incomplete, or not the model the stage needs."""


def _read_config(path: str | Path, what: str) -> tuple[Path, dict]:
    folder = Path(path)
    cfg = folder / "config.json"
    if not folder.is_dir() or not cfg.is_file():
        raise ModelError(f"{folder}: expected a {what} weights folder in the Hugging Face layout "
                         "(config.json + model.safetensors, as written by save_pretrained); "
                         "nothing can be downloaded here")
    if not any((folder / w).is_file() for w in WEIGHT_FILES):
        raise ModelError(f"{folder}: config.json found but no weights ({' or '.join(WEIGHT_FILES)})")
    return folder, json.loads(cfg.read_text())


def weights_sha256(path: str | Path) -> str:
    folder = Path(path)
    h = hashlib.sha256()
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            with open(folder / name, "rb") as f:
                while block := f.read(1 << 20):
                    h.update(block)
    return h.hexdigest()


def check_dinov2(path: str | Path) -> dict:
    """Validate a DINOv2 folder before any work; returns its config."""
    folder, cfg = _read_config(path, "DINOv2")
    if cfg.get("model_type") not in DINOV2_TYPES:
        raise ModelError(f"{folder}: model_type {cfg.get('model_type')!r} is not DINOv2 "
                         f"(expected one of {', '.join(DINOV2_TYPES)})")
    return cfg


def check_depth_anything(path: str | Path) -> dict:
    """Validate a Depth Anything folder; a V2 checkpoint must use V2 backbone indices."""
    folder, cfg = _read_config(path, "Depth Anything")
    if cfg.get("model_type") != "depth_anything":
        raise ModelError(f"{folder}: model_type {cfg.get('model_type')!r} is not depth_anything")
    backbone = cfg.get("backbone_config") or {}
    layers = backbone.get("num_hidden_layers")
    indices = list(backbone.get("out_indices") or [])
    named_v2 = "v2" in (str(cfg.get("_name_or_path", "")) + folder.name).lower()
    if named_v2 and layers and indices == list(range(layers - 3, layers + 1)):
        raise ModelError(f"{folder}: a Depth Anything V2 checkpoint with V1 backbone out_indices "
                         f"{indices}; V2 uses {v2_out_indices(layers)} (docs/source-formats.md). "
                         "Fix config.json instead of building V2 from a default config")
    return cfg


def v2_out_indices(layers: int) -> list[int]:
    """Depth Anything V2 taps four evenly spaced layers (3, 6, 9, 12 of 12)."""
    return [layers // 4, layers // 2, 3 * layers // 4, layers]


@functools.lru_cache(maxsize=4)
def load_dinov2(path: str, device: str, dtype: str):
    """The frozen backbone, loaded once per process (per path, device and dtype)."""
    import transformers

    cfg = check_dinov2(path)
    cls = getattr(transformers, DINOV2_TYPES[cfg["model_type"]])
    model = cls.from_pretrained(path, dtype=getattr(torch, dtype))
    return model.to(device).eval().requires_grad_(False)


@functools.lru_cache(maxsize=4)
def load_depth_anything(path: str, device: str, dtype: str):
    from transformers import DepthAnythingForDepthEstimation

    check_depth_anything(path)
    model = DepthAnythingForDepthEstimation.from_pretrained(path, dtype=getattr(torch, dtype))
    return model.to(device).eval().requires_grad_(False)


def pick_device(preference: str = "auto") -> tuple[str, str]:
    """(device, dtype): CUDA with fp16 where present, else the CPU in fp32."""
    if preference == "cpu" or not torch.cuda.is_available():
        return "cpu", "float32"
    return "cuda", "float16"


def make_tiny_models(out: str | Path, seed: int = 0) -> dict[str, Path]:
    """Tiny random DINOv2 (plain and with registers) and Depth Anything V2 folders."""
    from transformers import (
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        Dinov2Config,
        Dinov2Model,
        Dinov2WithRegistersConfig,
        Dinov2WithRegistersModel,
    )

    torch.manual_seed(seed)
    out = Path(out)
    small = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                 patch_size=14, image_size=98)
    paths = {"dinov2": out / "dinov2", "dinov2_registers": out / "dinov2-registers",
             "depth-anything": out / "depth-anything-v2"}
    for model, key in ((Dinov2Model(Dinov2Config(**small)), "dinov2"),
                       (Dinov2WithRegistersModel(Dinov2WithRegistersConfig(**small, num_register_tokens=4)),
                        "dinov2_registers")):
        with torch.no_grad():  # like trained DINOv2, tokens should say what the patch shows, not where
            model.embeddings.position_embeddings.mul_(0.05)
        model.save_pretrained(paths[key])
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=8, num_attention_heads=2,
                            intermediate_size=64, patch_size=14, image_size=98,
                            out_features=[f"stage{i}" for i in v2_out_indices(8)],
                            out_indices=v2_out_indices(8), reshape_hidden_states=False,
                            apply_layernorm=True)
    depth = DepthAnythingConfig(backbone_config=backbone.to_dict(), reassemble_hidden_size=32,
                                neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                                head_hidden_size=8, depth_estimation_type="relative")
    DepthAnythingForDepthEstimation(depth).save_pretrained(paths["depth-anything"])
    return paths
