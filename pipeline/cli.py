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
@click.option("--overwrite", is_flag=True, help="Discard earlier output instead of resuming.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
def prepare(dataset, root, out, workers, scheduler, config_path, overrides, labels,
            max_error_rate, overwrite, no_progress) -> None:
    """Preprocess a dataset into sharded WebDataset tars with Parquet indexes and a manifest."""
    from pipeline.config import ConfigError, load_config
    from pipeline.jobs import prepare as run_prepare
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
    try:
        source = read_vigor(root, config["labels"], config["semi_positives"],
                            config["val_fraction"], config["split_seed"])
    except LayoutError as err:
        raise click.ClickException(str(err)) from None

    def show_dashboard(client) -> None:
        link = getattr(client, "dashboard_link", None)
        click.echo(f"dask: {client.scheduler.address} "
                   f"dashboard: {link if link else 'unavailable (pip install bokeh)'}", err=True)

    result = run_prepare(source, config, out, workers=workers, scheduler=scheduler,
                         overwrite=overwrite, progress=not no_progress, on_client=show_dashboard)
    click.echo(format_summary(result, dataset))
    if result.manifest_path is None:
        sys.exit(1)
