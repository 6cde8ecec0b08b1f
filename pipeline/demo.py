"""`pipeline demo`: the main job end to end on a built-in synthetic world."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import load_config
from pipeline.inspect_sample import inspect_images
from pipeline.jobs import prepare
from pipeline.sources.vigor import read_vigor
from pipeline.summary import format_summary
from pipeline.synth.vigor_layout import write_vigor_world
from pipeline.verify import verify


def run_demo(out: Path, panoramas: int, workers: int) -> None:
    world, data = out / "vigor_world", out / "vigor_shards"
    click.echo(f"[1/4] synth: a {panoramas}-panorama VIGOR-layout world -> {world}")
    info = write_vigor_world(world, panoramas=panoramas, seed=0, workers=workers)
    click.echo(f"      {info['panoramas']} panoramas, {info['satellite']} satellite tiles")
    click.echo(f"[2/4] prepare --dataset vigor -> {data}")
    config = load_config("vigor", overrides=("shard_size=16",))
    source = read_vigor(str(world), config["labels"], config["semi_positives"],
                        config["val_fraction"], config["split_seed"])
    result = prepare(source, config, data, workers=workers)
    click.echo(format_summary(result, "vigor"))
    click.echo("[3/4] verify")
    report = verify(str(data / "manifest.json"))
    if not report.ok:
        raise click.ClickException(report.problems[0])
    click.echo(f"      OK: {report.shards} shards, {report.samples} samples")
    png = out / "sample.png"
    meta = inspect_images(str(data / "manifest.json"), source.samples[0].key, str(png))
    click.echo(f"[4/4] inspect {meta['key']} -> {png}")
