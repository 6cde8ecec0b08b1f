"""The paper configuration (configs/train/vigor.yaml) is FG2's model: widths follow the backbone."""

import numpy as np
import pytest
import torch

from pipeline.commands.training import train_config
from viewbridge import geometry
from viewbridge.model.config import ModelConfig
from viewbridge.model.descriptor_head import FG2DescriptorHead
from viewbridge.model.viewbridge import ViewBridge
from viewbridge.train import TrainConfig, train_step


@pytest.mark.slow
def test_paper_config_has_fg2_widths_and_trains_one_step_on_cpu():
    torch.manual_seed(0)
    cfg = train_config(None, ())
    model_cfg = ModelConfig.from_section(cfg["model"], feature_dim=1024)  # DINOv2 ViT-L/14
    assert (model_cfg.d_model, model_cfg.ffn_dim, model_cfg.heads, model_cfg.points) == (1024, 1024, 8, 4)
    assert model_cfg.known_yaw == "solve" and cfg["train"]["match_anchors"] == "matches"
    model = ViewBridge(model_cfg)
    assert model.ground.queries.shape == (41 * 41, 1024)
    assert model.ground.layers[0].ffn[0].out_features == 1024
    for head in (model.ground.head, model.satellite.proj):  # one per view, separate weights
        assert isinstance(head, FG2DescriptorHead)
        assert [b.conv1.out_channels for b in head.blocks] == [512, 256, 128]
        assert len(head.attention) == 3 and head.final.conv2.out_channels == 128
    assert model.ground.head.blocks[0].conv1.in_channels == model.satellite.proj.blocks[0].conv1.in_channels == 1024
    params = sum(p.numel() for p in model.parameters())
    assert 60e6 < params < 70e6, params  # 63.2 M (FG2's CVM, counted the same way: about 62 M + SimRefiner)
    layer = model.ground.layers[0]  # FG2's encoder: raw tokens, no query position, ReLU, shared height offsets
    assert isinstance(model.ground.input, torch.nn.Identity) and model.ground.pos is None
    assert isinstance(layer.ffn[1], torch.nn.ReLU) and layer.cross_attn.learned_refs == 1
    assert layer.cross_attn.dropout.p == 0.1 and 0 <= float(model.ground.queries.detach().min()) < 0.01
    r, t = geometry.pose_from_camera(np.array([[3.0, -2.0]]), np.array([30.0]))
    batch = {"grd_dino": torch.randn(1, 6, 12, 1024).half(), "sat_dino": torch.randn(1, 5, 5, 1024).half(),
             "gsd": torch.full((1,), 0.12), "sat_size": torch.full((1,), 630.0), "yaw": torch.full((1,), 30.0),
             "R": torch.tensor(r, dtype=torch.float32), "t": torch.tensor(t, dtype=torch.float32),
             "height": torch.zeros(1, 158, 158)}
    tc = TrainConfig(**cfg["train"], model=model_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    before = model.ground.queries.detach().clone()
    terms = train_step(model, opt, batch, tc, torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in terms.values()) and {"vce", "match", "height"} <= set(terms)
    assert not torch.equal(before, model.ground.queries)  # the backward reached the BEV queries
