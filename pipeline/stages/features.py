"""DINOv2 patch tokens of stored images, and their storage encodings (fp16, int8 + scale)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from viewbridge.errors import UserError

IMAGENET_MEAN = np.float32([0.485, 0.456, 0.406])
IMAGENET_STD = np.float32([0.229, 0.224, 0.225])
PATCH = 14


def to_model_input(images_bgr: list[np.ndarray], size_hw: tuple[int, int], normalize: str,
                   interpolation: int = cv2.INTER_AREA) -> torch.Tensor:
    """(B, 3, H, W) float32 RGB in [0, 1] at ``size_hw``, optionally ImageNet-normalised."""
    batch = []
    for img in images_bgr:
        if img.shape[:2] != tuple(size_hw):
            img = cv2.resize(img, (size_hw[1], size_hw[0]), interpolation=interpolation)
        batch.append((img[..., ::-1].astype(np.float32) / 255.0).transpose(2, 0, 1))
    return normalised(torch.from_numpy(np.ascontiguousarray(np.stack(batch))), normalize)


def normalised(pixels: torch.Tensor, normalize: str) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1], as is ('none') or with ImageNet's mean and std ('imagenet')."""
    if normalize == "none":
        return pixels
    if normalize != "imagenet":
        raise UserError(f"normalize={normalize!r}: expected 'none' or 'imagenet'")
    mean, std = (torch.tensor(v, device=pixels.device).view(1, 3, 1, 1) for v in (IMAGENET_MEAN, IMAGENET_STD))
    return (pixels - mean) / std


@torch.inference_mode()
def patch_tokens(model, pixels: torch.Tensor, device: str, dtype: str) -> np.ndarray:
    """Last-layer normalised patch tokens (B, h, w, C) as float32; CLS and registers dropped."""
    return token_map(model, pixels.to(device=device, dtype=getattr(torch, dtype))).float().cpu().numpy()


def token_map(model, pixels: torch.Tensor) -> torch.Tensor:
    """(B, h, w, C) last-layer patch tokens of (B, 3, H, W) pixels on the model's device."""
    h, w = pixels.shape[-2] // PATCH, pixels.shape[-1] // PATCH
    out = model(pixel_values=pixels).last_hidden_state
    skip = 1 + int(getattr(model.config, "num_register_tokens", 0) or 0)
    return out[:, skip:, :].reshape(out.shape[0], h, w, out.shape[-1])


def tensor_input(images_rgb: torch.Tensor, size_hw: tuple[int, int], normalize: str) -> torch.Tensor:
    """:func:`to_model_input` for a uint8 (B, H, W, 3) RGB batch already on its device (antialiased
    bilinear resize instead of OpenCV's area filter)."""
    x = images_rgb.permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != tuple(size_hw):
        x = torch.nn.functional.interpolate(x, size=tuple(size_hw), mode="bilinear", antialias=True,
                                            align_corners=False)
    return normalised(x, normalize)


def encode_tokens(tokens: np.ndarray, dtype: str) -> dict[str, np.ndarray]:
    """Arrays to store for (h, w, C) tokens: fp16, or int8 with one fp16 scale per token."""
    if dtype == "float16":
        return {"": tokens.astype(np.float16)}
    if dtype == "int8":
        scale = np.abs(tokens).max(axis=-1, keepdims=True) / 127.0
        scale = np.maximum(scale, 1e-12).astype(np.float16)
        q = np.clip(np.round(tokens / scale.astype(np.float32)), -127, 127).astype(np.int8)
        return {"": q, ".scale": scale}
    raise UserError(f"feature dtype {dtype!r}: expected 'float16' or 'int8'")


def decode_tokens(stored: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`encode_tokens`, to float32."""
    if stored.dtype == np.int8:
        if scale is None:
            raise UserError("int8 tokens need their .scale member")
        return stored.astype(np.float32) * scale.astype(np.float32)
    return stored.astype(np.float32)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-token cosine similarity of (..., C) arrays."""
    num = (a * b).sum(-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return num / np.maximum(den, 1e-12)
