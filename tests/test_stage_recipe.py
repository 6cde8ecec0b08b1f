"""The recipe "a new model stage" (docs/architecture.md): one module and one registry row, and its
field reaches the training batch with the dtype it declared."""

import json
import sys
import textwrap

import numpy as np
import pytest
import torch
from dask.distributed import LocalCluster

from pipeline import model_stages
from pipeline.commands.training import training_fields
from pipeline.model_stages import registry
from pipeline.model_stages.spec import ModelStage, StreamField
from pipeline.stream import open_stream
from tests.conftest import run_prepare, small_config
from viewbridge.errors import UserError

# The whole new stage: what a contributor writes in pipeline/model_stages/<name>.py.
STAGE_MODULE = textwrap.dedent('''
    """A toy stage: each satellite crop's mean RGB colour (stages get BGR images) times the gain, as float32."""
    import json
    from pathlib import Path

    import numpy as np

    from pipeline.model_stages.spec import ModelStage, StreamField


    def check_weights(folder):
        return json.loads((Path(folder) / "config.json").read_text())


    def run(samples, section, device, dtype):
        gain = check_weights(section["weights"])["gain"]
        return {key: {"sat_colour.npy": (s["sat"][..., ::-1].reshape(-1, 3).mean(0) * gain).astype(np.float32)}
                for key, s in samples}, {}


    def describe(section, common, markers):
        return {"sat_colour.npy": {**common, "dtype": "float32", "shape": [3],
                                   "meaning": "mean colour of the satellite crop times the gain"}}


    STAGE = ModelStage(name="colour", weights_flag="--colour", check_weights=check_weights, run=run,
                       describe=describe, stream_fields={"sat_colour": StreamField("sat_colour.npy", "float32")},
                       stored_bytes=lambda config: (1536, "one 3-float array"), time_forward=lambda config: 0.0)
''')


@pytest.fixture
def colour_stage(tmp_path, monkeypatch):
    """The module on the import path and its one registry row."""
    (tmp_path / "colour_stage.py").write_text(STAGE_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import colour_stage

    monkeypatch.setattr(model_stages, "STAGES", registry((*model_stages.STAGES.values(), colour_stage.STAGE)))
    yield colour_stage
    sys.modules.pop("colour_stage", None)


def test_a_new_stage_is_one_module_and_one_row_and_its_field_reaches_the_batch(colour_stage, vigor_world,
                                                                                tmp_path):
    weights = tmp_path / "colour_weights"
    weights.mkdir()
    (weights / "config.json").write_text(json.dumps({"gain": 2.0}))
    config = small_config()
    config["colour"] = {"weights": str(weights), "batch_size": 4}  # its config section, in memory
    out = tmp_path / "out"
    # a real scheduler whose workers run in this process: they see the registry row the fixture added
    # (a stage module under pipeline/model_stages/ is registered wherever pipeline is imported)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        run_prepare(vigor_world, out, config, scheduler=cluster.scheduler_address)
        run_prepare(vigor_world, out, config, stages=("images", "colour"), scheduler=cluster.scheduler_address)
    manifest = json.loads((out / "manifest.json").read_text())
    assert "sat_colour.npy" in manifest["fields"]
    fields = training_fields(manifest)
    assert "sat_colour" in fields
    seen = 0
    for batch in open_stream(str(out / "manifest.json"), "all", fields=(*fields, "sat"), batch_size=4,
                             shuffle=False):
        assert batch["sat_colour"].dtype == torch.float32  # as declared
        want = batch["sat"].numpy().reshape(len(batch["key"]), -1, 3).mean(1) * 2.0
        np.testing.assert_allclose(batch["sat_colour"].numpy(), want, rtol=1e-5)
        seen += len(batch["key"])
    assert seen == manifest["counts"]["written"]


def test_two_stages_that_claim_one_field_are_refused_at_registration():
    dinov2 = model_stages.STAGES["dinov2"]
    rival = ModelStage(**{**dinov2.__dict__, "name": "rival",
                          "stream_fields": {"grd_dino": StreamField("rival.npy", "float32")}})
    with pytest.raises(UserError, match="'dinov2' and 'rival' both claim the stream field 'grd_dino'"):
        registry((*model_stages.STAGES.values(), rival))
    pano = ModelStage(**{**dinov2.__dict__, "name": "pano_writer",
                         "stream_fields": {"pano": StreamField("p.npy", "uint8")}})
    with pytest.raises(UserError, match="'images' and 'pano_writer' both claim"):
        registry((pano,))


def test_each_shipped_stage_flag_is_a_prepare_option():
    """The weights flags a stage names (``weights_flag``) are the options `prepare` declares."""
    from click.testing import CliRunner

    from pipeline.cli import main

    options = {o for p in main.commands["prepare"].params for o in p.opts}
    for name in model_stages.stage_names():
        assert model_stages.model_stage(name).weights_flag in options, name
    assert "--dinov2" in CliRunner().invoke(main, ["prepare", "--help"]).output
