"""int8 features dequantised on the training device equal the CPU dequantisation, bit for bit."""

import pytest
import torch

from pipeline.stream import open_stream
from tests.conftest import built_once, model_config, run_prepare
from viewbridge.batch import batch_to


@pytest.fixture(scope="module")
def int8_dataset(vigor_world, tiny_models, tmp_path_factory):
    return built_once(tmp_path_factory, "int8_dataset", lambda out: run_prepare(
        vigor_world, out, model_config(tiny_models, "dinov2.dtype=int8"), stages=("images", "dinov2")))[0]


@pytest.mark.slow
@pytest.mark.parametrize("orientation", ["known", "unknown"])
def test_device_dequantisation_equals_the_cpu_one(int8_dataset, orientation):
    manifest = str(int8_dataset / "manifest.json")
    kw = dict(fields=("grd_dino", "sat_dino", "meta"), batch_size=8, shuffle=False, orientation=orientation)
    cpu = list(open_stream(manifest, "all", **kw, dequantize="cpu"))
    raw = list(open_stream(manifest, "all", **kw, dequantize="device"))
    assert len(cpu) == len(raw) == 4
    device = "cuda" if torch.cuda.is_available() else "cpu"
    for a, b in zip(cpu, raw, strict=True):
        assert b["grd_dino"].dtype == torch.int8 and b["grd_dino_scale"].dtype == torch.float16
        assert b["grd_dino"].nbytes < a["grd_dino"].nbytes  # half the bytes cross to the device
        moved = batch_to(b, device)
        assert "grd_dino_scale" not in moved and moved["grd_dino"].dtype == torch.float16
        for f in ("grd_dino", "sat_dino"):
            assert torch.equal(moved[f].cpu(), a[f]), f
        assert torch.equal(moved["yaw"].cpu(), a["yaw"])  # the same heading rolled the tokens and the scales
