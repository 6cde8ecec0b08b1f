"""`pipeline`: thin click commands over the pipeline's Python API."""

from __future__ import annotations

import sys

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Turn raw cross-view datasets (VIGOR, DReSS-D) into verified, streamable shards."""


@main.command()
@click.option("--layout", type=click.Choice(["vigor"]), default="vigor", show_default=True,
              help="On-disk layout to write.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output root.")
@click.option("--panoramas", default=200, show_default=True, help="Cameras, spread over the cities.")
@click.option("--seed", default=0, show_default=True)
@click.option("--workers", default=2, show_default=True, help="Render processes.")
def synth(layout: str, out: str, panoramas: int, seed: int, workers: int) -> None:
    """Render a synthetic city into a real dataset layout (the truth goes to OUT/_synth/)."""
    from pipeline.synth.vigor_layout import write_vigor_world

    info = write_vigor_world(out, panoramas=panoramas, seed=seed, workers=workers)
    click.echo(f"synth {layout}: {info['panoramas']} panoramas, {info['satellite']} satellite "
               f"tiles over {', '.join(info['cities'])} -> {out}")


@main.command()
@click.option("--dataset", type=click.Choice(["vigor"]), required=True)
@click.option("--root", required=True, help="Dataset root: a local path or an fsspec URL.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--workers", default=2, show_default=True, help="LocalCluster worker processes.")
@click.option("--scheduler", default=None, help="Use an existing Dask cluster (tcp://host:8786).")
@click.option("--config", "config_path", default=None, help="YAML config (default configs/<dataset>.yaml).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config key, e.g. --set pano.height=256 (repeatable).")
@click.option("--labels", default=None, help="Label folder: auto | corrected | original | <folder>.")
@click.option("--max-error-rate", type=float, default=None,
              help="Fail (exit 1, no manifest) when quarantined/input exceeds this.")
@click.option("--stages", default="images", show_default=True,
              help="Comma-separated: images,dinov2,height. Images are always kept up to date; model "
                   "stages already in OUT stay unless recomputed.")
@click.option("--dinov2", "dinov2_path", default=None, help="DINOv2 weights folder (Hugging Face layout).")
@click.option("--depth-model", "depth_path", default=None, help="Depth Anything V2 weights folder.")
@click.option("--overwrite", is_flag=True, help="Discard earlier output instead of resuming.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
def prepare(dataset, root, out, workers, scheduler, config_path, overrides, labels,
            max_error_rate, stages, dinov2_path, depth_path, overwrite, no_progress) -> None:
    """Preprocess a dataset into sharded WebDataset tars with Parquet indexes and a manifest."""
    from pipeline.config import ConfigError, load_config
    from pipeline.jobs import prepare as run_prepare
    from pipeline.models import ModelError
    from pipeline.sources.vigor import LayoutError, read_vigor
    from pipeline.summary import format_summary

    try:
        config = load_config(dataset, config_path, overrides)
    except ConfigError as err:
        raise click.UsageError(str(err)) from None
    if labels:
        config["labels"] = labels
    if max_error_rate is not None:
        config["max_error_rate"] = max_error_rate
    if dinov2_path:
        config["dinov2"]["weights"] = dinov2_path
    if depth_path:
        config["height"]["weights"] = depth_path
    try:
        source = read_vigor(root, config["labels"], config["semi_positives"],
                            config["val_fraction"], config["split_seed"])
    except LayoutError as err:
        raise click.ClickException(str(err)) from None

    def show_dashboard(client) -> None:
        link = getattr(client, "dashboard_link", None)
        click.echo(f"dask: {client.scheduler.address} "
                   f"dashboard: {link if link else 'unavailable (pip install bokeh)'}", err=True)

    try:
        result = run_prepare(source, config, out, workers=workers, scheduler=scheduler,
                             overwrite=overwrite, progress=not no_progress, on_client=show_dashboard,
                             stages=tuple(s.strip() for s in stages.split(",") if s.strip()))
    except (ModelError, ValueError) as err:
        raise click.ClickException(str(err)) from None
    click.echo(format_summary(result, dataset))
    if result.manifest_path is None:
        sys.exit(1)


@main.command()
@click.argument("manifest")
@click.option("--no-decode", is_flag=True, help="Check sizes and checksums only.")
def verify(manifest: str, no_decode: bool) -> None:
    """Check a dataset's checksums, counts, schema, and that every sample decodes."""
    from pipeline.manifest import ManifestError
    from pipeline.verify import verify as run_verify

    try:
        report = run_verify(manifest, decode=not no_decode, progress=True)
    except ManifestError as err:
        raise click.ClickException(str(err)) from None
    click.echo(f"verify: {report.shards} shards, {report.samples} samples, "
               f"{report.bytes / 1e6:.1f} MB")
    if not report.ok:
        click.echo(f"FAILED: {len(report.problems)} problem(s); first: {report.problems[0]}", err=True)
        for p in report.problems[1:10]:
            click.echo(f"  also: {p}", err=True)
        sys.exit(1)
    click.echo("OK")


@main.command()
@click.argument("manifest")
@click.option("--key", default=None, help="Sample key (default: the first in the index).")
@click.option("--out", "out_png", required=True, help="PNG to write.")
def inspect(manifest: str, key: str | None, out_png: str) -> None:
    """Draw one sample: panorama with compass marks, satellite crop with camera and north."""
    from pipeline.inspect_sample import inspect_images

    if key is None:
        import fsspec
        import pyarrow.parquet as pq

        from pipeline.manifest import shard_url

        with fsspec.open(shard_url(manifest, "index.parquet"), "rb") as f:
            key = pq.read_table(f, columns=["key"])["key"][0].as_py()
    try:
        meta = inspect_images(manifest, key, out_png)
    except KeyError as err:
        raise click.ClickException(str(err.args[0])) from None
    click.echo(f"inspect: {key} ({meta['city']}) -> {out_png}")


@main.command()
@click.option("--out", default="demo", show_default=True, type=click.Path(file_okay=False))
@click.option("--panoramas", default=60, show_default=True)
@click.option("--workers", default=2, show_default=True)
def demo(out: str, panoramas: int, workers: int) -> None:
    """Synthesize a world, prepare it, verify it, and draw a sample (the main job, end to end)."""
    from pathlib import Path

    from pipeline.demo import run_demo

    run_demo(Path(out), panoramas, workers)


@main.command()
@click.argument("manifest")
@click.option("--to", "dest", required=True, help="Destination folder URL (s3://, gs://, file://, ...).")
def publish(manifest: str, dest: str) -> None:
    """Upload a dataset, verify every shard at the destination, and write the manifest last."""
    from pipeline.publish import publish as run_publish

    info = run_publish(manifest, dest)
    click.echo(f"publish: {info['shards']} shards, {info['bytes'] / 1e6:.1f} MB -> {info['manifest']}")


@main.group()
def models() -> None:
    """Model folders for the prepare stages."""


@models.command("tiny")
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--seed", default=0, show_default=True)
def models_tiny(out: str, seed: int) -> None:
    """Write tiny random-initialised DINOv2 and Depth Anything V2 folders (for tests and demos)."""
    from pipeline.models import make_tiny_models

    for name, path in make_tiny_models(out, seed).items():
        click.echo(f"{name}: {path}")
