"""FG2's BEV encoder details (docs/fidelity.md, "BEV encoder details") as the paper config's defaults,
and the CPU recipes' encoder as options."""

from dataclasses import asdict

import pytest
import torch

from viewbridge.checkpoint import save_checkpoint
from viewbridge.errors import UserError
from viewbridge.model.config import PRE_FG2_ENCODER, ModelConfig
from viewbridge.model.deformable import DeformableAttention
from viewbridge.model.viewbridge import ViewBridge
from viewbridge.train import load_model

SMALL = dict(bev_n=5, layers=1, d_model=8, ffn_dim=8, feature_dim=8, heads=2, points=2, desc_dim=8,
             refiner_channels=2, refiner_hidden=8, matches=16)


def test_shared_height_offsets_are_one_attention_module_called_at_each_height():
    """FG2 calls one MultiScaleDeformableAttention per height: the offsets and weights are the same at
    every height, only the reference point moves."""
    torch.manual_seed(0)
    heights = 3
    shared = DeformableAttention(8, 2, heights, 2, wrap_x=True, shared_refs=True).eval()
    single = DeformableAttention(8, 2, 1, 2, wrap_x=True).eval()
    single.load_state_dict(shared.state_dict())
    query, value = torch.randn(2, 6, 8), torch.randn(2, 4, 10, 8)
    ref = torch.rand(6, heights, 2)
    out = shared(query, ref, value)
    assert out.shape == (2, 6, heights, 8)
    for h in range(heights):
        torch.testing.assert_close(out[:, :, h], single(query, ref[:, h:h + 1], value)[:, :, 0])
    per_height = DeformableAttention(8, 2, heights, 2, wrap_x=True)
    assert per_height.offsets.out_features == heights * shared.offsets.out_features


def test_attention_dropout_acts_in_training_only():
    torch.manual_seed(0)
    model = ViewBridge(ModelConfig(**SMALL))
    tokens = torch.randn(1, 4, 8, 8)
    model.eval()
    first = model.ground(tokens)[0]
    torch.testing.assert_close(model.ground(tokens)[0], first)
    model.train()
    assert not torch.allclose(model.ground(tokens)[0], model.ground(tokens)[0])


def test_raw_tokens_need_the_token_width_and_the_error_names_both_ways_out():
    with pytest.raises(UserError, match=r"model.token_input=raw .* model.d_model must be 8 \(auto\), not 16.*"
                                        r"model.token_input=projected"):
        ModelConfig(**{**SMALL, "d_model": 16})
    projected = ViewBridge(ModelConfig(**{**SMALL, "d_model": 16, "token_input": "projected"}))
    assert projected.ground.input[1].out_features == 16
    with pytest.raises(UserError, match="model.height_offsets='both': expected shared or per_height"):
        ModelConfig(**{**SMALL, "height_offsets": "both"})


def test_a_checkpoint_from_before_the_encoder_options_loads_with_the_encoder_it_was_trained_with(tmp_path):
    """Old checkpoints have no encoder keys: they were trained with GELU, projected tokens, learned query
    positions and per-height offsets, and must load as that model, not as FG2's."""
    torch.manual_seed(0)
    old = ViewBridge(ModelConfig(**{**SMALL, **PRE_FG2_ENCODER})).eval()
    config = {k: v for k, v in asdict(old.cfg).items() if k not in PRE_FG2_ENCODER}
    save_checkpoint(tmp_path / "old.pt", {"model": old.state_dict()}, {"model_config": config})
    model, cfg = load_model(tmp_path / "old.pt")
    assert (cfg.activation, cfg.token_input, cfg.height_offsets) == ("gelu", "projected", "per_height")
    tokens = torch.randn(1, 4, 8, 8)
    torch.testing.assert_close(model.ground(tokens)[0], old.ground(tokens)[0])
