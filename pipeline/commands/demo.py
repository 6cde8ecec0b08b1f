"""`pipeline demo`: the main job end to end on built-in synthetic worlds and tiny models."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.commands.evaluate_matches import evaluate, format_table
from pipeline.commands.inspect_sample import inspect_cvfm, inspect_images
from pipeline.commands.predict_matches import PredictOptions, predict, write_sparse
from pipeline.commands.summary import format_summary
from pipeline.commands.training import format_results, run_evaluate, run_train, train_config
from pipeline.commands.verify import verify
from pipeline.model_stages.models import make_tiny_models
from pipeline.prepare.job import prepare
from pipeline.prepare.sources import read_source
from pipeline.settings.config import load_config
from pipeline.settings.resources import CONFIG_DIR
from pipeline.synth.dressd_layout import write_dressd_world
from pipeline.synth.vigor_layout import write_vigor_world

SMALL = ("shard_size=8", "pano.height=256", "pano.width=512", "sat.size=256", "sat.gsd=0.3",
         "dinov2.pano_input=[182,364]", "dinov2.sat_input=[182,182]", "height.size=64")
CVFM_SMALL = ("shard_size=6", "pano.height=256", "pano.width=512", "dinov2.pano_input=[182,364]",
              "dinov2.sat_input=[182,182]")
TINY_TRAIN = str(CONFIG_DIR / "train" / "tiny.yaml")


def _prepare(dataset: str, world: Path, out: Path, overrides: tuple, workers: int, stages=("images",),
             models: dict | None = None):
    config = load_config(dataset, overrides=overrides)
    if models:
        config["dinov2"]["weights"], config["height"]["weights"] = models["dinov2"], models["depth-anything"]
    source = read_source(dataset, str(world), config)
    result = prepare(source, config, out, workers=workers, stages=stages)
    click.echo(format_summary(result, dataset))
    report = verify(str(out / "manifest.json"))
    if not report.ok:
        raise click.ClickException(report.problems[0])
    click.echo(f"      verify OK: {report.shards} shards, {report.samples} samples")
    return source


def run_demo(out: Path, panoramas: int, workers: int) -> None:
    click.echo(f"[1/7] synth: a {panoramas}-panorama VIGOR-layout world, tiny models")
    write_vigor_world(out / "vigor_world", panoramas=panoramas, seed=0, workers=workers)
    models = {k: str(v) for k, v in make_tiny_models(out / "models").items()}
    click.echo("[2/7] prepare --dataset vigor --stages images,dinov2,height")
    data = out / "vigor_shards"
    source = _prepare("vigor", out / "vigor_world", data, SMALL, workers, ("images", "dinov2", "height"), models)
    png = out / "vigor_sample.png"
    inspect_images(str(data / "manifest.json"), source.samples[0].key, str(png))
    click.echo(f"[3/7] inspect -> {png}")
    click.echo("[4/7] synth --layout dressd, build-cvfm --stages images,dinov2")
    write_dressd_world(out / "dressd_world", panoramas=12, seed=0, workers=workers)
    cvfm = out / "cvfm"
    cvfm_source = _prepare("cvfm", out / "dressd_world", cvfm, CVFM_SMALL, workers, ("images", "dinov2"), models)
    inspect_cvfm(str(cvfm / "manifest.json"), cvfm_source.samples[0].key, str(out / "cvfm_sample.png"))
    click.echo(f"      inspect -> {out / 'cvfm_sample.png'}")
    click.echo("[5/7] train (tiny configuration, 2 epochs) from the stream")
    cfg = train_config(TINY_TRAIN, ("train.epochs=2",))
    run_train(str(data / "manifest.json"), "same_area/train", cfg, str(out / "run"), log=click.echo)
    click.echo("[6/7] evaluate (unknown orientation: DINOv2 on the pixel-rolled panoramas, as the paper)")
    online = train_config(TINY_TRAIN, ("backbone.source=online", f"backbone.weights={models['dinov2']}",
                                       "backbone.pano_input=[182,364]", "backbone.sat_input=[182,182]"))
    rows = [run_evaluate(str(data / "manifest.json"), "same_area/test", str(out / "run" / "last.pt"), ori, False,
                         setting, None)[0] for ori, setting in (("known", cfg), ("unknown", online))]
    click.echo(format_results(rows))
    click.echo("[7/7] predict-matches on CVFM with the VIGOR-trained model (as the paper's Tab. 3), evaluate-matches")
    match_rows, _, _ = predict(str(cvfm / "manifest.json"), str(out / "run" / "last.pt"), PredictOptions(),
                               progress=False)
    write_sparse(str(out / "cvfm_matches.parquet"), match_rows, {})
    scores, info = evaluate(str(cvfm / "manifest.json"), (f"tiny={out / 'cvfm_matches.parquet'}",))
    click.echo(format_table(scores, info))
    click.echo(f"demo: everything is under {out}/ (a 2-epoch tiny model localises no better than the crop centre)")
