"""Model configuration with the paper's defaults (Sec. 4.2)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from viewbridge.errors import UserError

# the values each string option takes (the config schema suggests the closest of them for a typo)
CHOICES = {"surface": ("accumulated", "weighted", "max", "fg2"), "dustbin": ("vector", "scalar"),
           "eval_matches": ("multinomial", "topk"), "known_yaw": ("solve", "given"), "head": ("mlp", "fg2"),
           "activation": ("relu", "gelu"), "token_input": ("raw", "projected"), "query_pos": ("none", "learned"),
           "query_init": ("uniform", "normal"), "height_offsets": ("shared", "per_height")}

# the encoder before FG2's details were options: what a checkpoint without these keys was trained with
PRE_FG2_ENCODER = {"activation": "gelu", "token_input": "projected", "query_pos": "learned", "query_init": "normal",
                   "height_offsets": "per_height", "attn_dropout": 0.0}


@dataclass
class ModelConfig:
    bev_n: int = 41  # BEV grid points per side
    extent_m: float = 71.0  # metres covered edge to edge, centred on the camera / crop centre
    heights: int = 11  # M height layers
    z_min: float = -10.0
    z_max: float = 10.0
    layers: int = 6  # ground BEV encoder layers
    d_model: int = 1024  # the BEV queries' width (FG2: the DINOv2 width)
    heads: int = 8
    points: int = 4  # deformable sampling points per reference
    desc_dim: int = 128
    tau: float = 0.1
    surface: str = "accumulated"  # accumulated | weighted | max | fg2 (softmax fusion, argmax height)
    dustbin: str = "vector"  # vector: a score per BEV cell and direction | scalar: FG2's one dustbin score
    refiner: bool = True
    refiner_local: bool = True
    refiner_global: bool = True
    refiner_gate: bool = True
    refiner_channels: int = 4
    refiner_hidden: int = 256
    matches: int = 1024  # correspondences fed to Procrustes
    eval_matches: str = "multinomial"  # at test time: multinomial (FG2: 1024 drawn without replacement, seeded) | topk
    match_replacement: bool = False  # training draws (matches, RANSAC sets): FG2's torch.multinomial has none
    ransac_threshold_m: float = 2.5  # RANSAC inlier distance (paper suppl. D: 2.5 m, 1.4 cells of its grid)
    feature_dim: int = 1024  # channels of the cached backbone tokens (ViT-L: 1024)
    known_yaw: str = "solve"  # known orientation: solve (FG2: full Procrustes, yaw error reported) | given
    ffn_dim: int = 1024  # hidden width of the encoder's FFN (FG2: 1024, mmcv FFN's); 0: twice d_model
    activation: str = "relu"  # the encoder FFN's: relu (FG2's mmcv FFN) | gelu
    token_input: str = "raw"  # raw: the tokens are the attention values (FG2; d_model = feature_dim) | projected
    query_pos: str = "none"  # none: FG2's queries carry no positional embedding | learned
    query_init: str = "uniform"  # the BEV queries' init: uniform [0, 1) (FG2's torch.rand) | normal (std 0.02)
    height_offsets: str = "shared"  # shared: one set of offsets and weights at every height (FG2) | per_height
    attn_dropout: float = 0.1  # dropout on each attention output (mmcv's MultiScaleDeformableAttention default)
    head: str = "mlp"  # descriptor heads: mlp | fg2 (residual conv blocks + linear-attention transformer)
    head_channels: tuple[int, ...] = (512, 256, 128)  # fg2: widths of the conv blocks before the attention
    head_layers: int = 3  # fg2: linear-attention layers

    def __post_init__(self):
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise UserError(f"model.{name}={getattr(self, name)!r}: expected {' or '.join(allowed)}")
        if self.token_input == "raw" and self.d_model != self.feature_dim:
            raise UserError(f"model.token_input=raw feeds the {self.feature_dim}-wide tokens to the encoder as "
                            f"they are, so model.d_model must be {self.feature_dim} (auto), not {self.d_model}; "
                            "or set model.token_input=projected")
        self.head_channels = tuple(int(c) for c in self.head_channels)

    @classmethod
    def from_checkpoint(cls, values: dict) -> ModelConfig:
        """A checkpoint's config; one written before the encoder options keeps the encoder it was trained
        with (``PRE_FG2_ENCODER``)."""
        return cls(**{**PRE_FG2_ENCODER, **values})

    @classmethod
    def from_section(cls, section: dict, feature_dim: int) -> ModelConfig:
        """The config of a ``model:`` section whose ``auto`` widths follow the backbone's
        ``feature_dim``: ``d_model: auto`` is the feature width (FG2), ``ffn_dim: auto`` is d_model."""
        values = dict(section)
        if values.get("feature_dim", "auto") == "auto":
            values["feature_dim"] = feature_dim
        if values.get("d_model") == "auto":
            values["d_model"] = values["feature_dim"]
        if values.get("ffn_dim") == "auto":
            values["ffn_dim"] = values["d_model"]
        return cls(**values)

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]
