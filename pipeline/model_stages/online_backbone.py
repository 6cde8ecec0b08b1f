"""The online backbone: DINOv2 tokens computed from each streamed batch's images during training.

The cached features (``pipeline prepare --stages dinov2``) are the default and far cheaper; the
online path serves backbones not cached yet (tests check that both feed the model the same tokens).
"""

from __future__ import annotations

import torch

from pipeline.model_stages import models
from pipeline.stages import features


def image_tokens(model, images: dict, cfg: dict) -> dict:
    """``grd_dino`` / ``sat_dino`` tokens of uint8 RGB ``pano`` / ``sat`` batches already on the model's
    device, at ``cfg``'s ``pano_input`` / ``sat_input`` sizes and ``normalize`` setting."""
    return {member: features.token_map(model, features.tensor_input(images[view], cfg[size], cfg["normalize"]))
            for view, member, size in (("pano", "grd_dino", "pano_input"), ("sat", "sat_dino", "sat_input"))}


class OnlineFeatures:
    """Wraps a stream of image batches; yields them with ``grd_dino`` / ``sat_dino`` added.

    Resumable like the stream it wraps (``set_epoch``, ``state_dict``, ``load_state_dict``).
    """

    def __init__(self, loader, cfg: dict, device: str):
        self.loader, self.cfg, self.device = loader, cfg, device
        self.model = models.load_dinov2(cfg["weights"], device, "float32")

    @property
    def feature_dim(self) -> int:
        return int(self.model.config.hidden_size)

    def __iter__(self):
        for batch in self.loader:
            batch = dict(batch)
            images = {view: batch.pop(view).to(self.device) for view in ("pano", "sat")}
            with torch.no_grad():
                batch.update(image_tokens(self.model, images, self.cfg))
            yield batch

    def __len__(self) -> int:
        return len(self.loader)

    def set_epoch(self, epoch: int) -> None:
        self.loader.set_epoch(epoch)

    def state_dict(self) -> dict:
        return self.loader.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.loader.load_state_dict(state)
