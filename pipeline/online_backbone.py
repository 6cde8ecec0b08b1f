"""The online backbone: DINOv2 tokens computed from each streamed batch's images during training.

The cached features (``pipeline prepare --stages dinov2``) are the default and far cheaper; the
online path serves backbones not cached yet (tests check that both feed the model the same tokens).
"""

from __future__ import annotations

import torch

from pipeline import models
from pipeline.stages import features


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
            with torch.no_grad():
                for view, member, size in (("pano", "grd_dino", self.cfg["pano_input"]),
                                           ("sat", "sat_dino", self.cfg["sat_input"])):
                    pixels = features.tensor_input(batch.pop(view).to(self.device), size, self.cfg["normalize"])
                    batch[member] = features.token_map(self.model, pixels)
            yield batch

    def __len__(self) -> int:
        return len(self.loader)

    def set_epoch(self, epoch: int) -> None:
        self.loader.set_epoch(epoch)

    def state_dict(self) -> dict:
        return self.loader.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.loader.load_state_dict(state)
