"""`pipeline`: thin click commands over the pipeline's Python API."""

from __future__ import annotations

import sys

import click

from pipeline.settings.console import configure, progress, say, verbosity
from pipeline.settings.datasets import LAYOUTS, PREPARE_DATASETS
from pipeline.storage.provenance import package_version

EXIT_CODES = ("Exit codes: 0 done; 1 a user error (one line on stderr saying what and where); 2 a usage error "
              "(a wrong option); 70 an internal error, a bug (one line; the traceback with -v); 130 interrupted.")
INTERNAL_ERROR = 70  # sysexits' EX_SOFTWARE

ALLOW_PARTIAL = click.option(
    "--allow-partial", is_flag=True,
    help="Accept a root where a city lacks some of its split files (a partial download); the missing files "
         "are named in the summary, the manifest's source.missing_split_files and the report.")


def show_version(ctx: click.Context, _param, value: bool) -> None:
    if value and not ctx.resilient_parsing:
        from pipeline.storage.provenance import code_version, commit

        click.echo(f"pipeline {code_version()} (viewbridge {package_version()}, commit {commit() or 'unknown'})")
        ctx.exit()


@click.group(context_settings={"help_option_names": ["-h", "--help"]}, epilog=EXIT_CODES)
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=show_version,
              help="Print the package version and the commit it was built from, then exit.")
@click.option("-v", "--verbose", count=True, help="More output: -v info logs (Dask, model loaders), -vv debug; "
                                                   "an internal error shows its traceback.")
@click.option("-q", "--quiet", is_flag=True, help="Errors only: no result lines, no progress bars.")
def main(verbose: int, quiet: bool) -> None:
    """Turn raw cross-view datasets (VIGOR, DReSS-D) into verified, streamable shards."""
    configure(-1 if quiet else verbose)


@main.command()
@click.option("--layout", type=click.Choice(LAYOUTS), default="vigor", show_default=True,
              help="On-disk layout to write.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output root.")
@click.option("--panoramas", default=200, show_default=True, help="Cameras, spread over the cities.")
@click.option("--seed", default=0, show_default=True, help="Seed of the city, the cameras and the splits.")
@click.option("--workers", default=2, show_default=True, help="Render processes.")
@click.option("--test-fraction", type=click.FloatRange(0, 1), default=None,
              help="VIGOR: share of each city's panoramas in the same-area test list [default: 0.5, VIGOR's].")
@click.option("--pano-size", default=None, metavar="HxW",
              help="VIGOR: panorama size [default: 1024x2048, VIGOR's]; prepare such a world with "
                   "--set source_sizes.pano=[H,W].")
@click.option("--neighbour-tiles", is_flag=True,
              help="VIGOR: also write every grid tile next to a labelled one, as VIGOR's satellite folder "
                   "covers its area (for prepare --set sat.fill=mosaic).")
def synth(layout: str, out: str, panoramas: int, seed: int, workers: int, test_fraction: float | None,
          pano_size: str | None, neighbour_tiles: bool) -> None:
    """Render a synthetic city into a real dataset layout (the truth goes to OUT/_synth/)."""
    from pipeline.synth import WRITERS

    options = {}
    if test_fraction is not None:
        options["test_fraction"] = test_fraction
    if pano_size is not None:
        h, _, w = pano_size.partition("x")
        if not (h.isdigit() and w.isdigit() and int(w) == 2 * int(h) > 0):
            raise click.BadParameter(f"{pano_size!r}: expected HxW with W = 2 H (equirectangular), "
                                     "e.g. 512x1024", param_hint="--pano-size")
        options["pano_size"] = (int(h), int(w))
    if neighbour_tiles:
        options["neighbour_tiles"] = True
    if options and layout != "vigor":
        raise click.UsageError("--test-fraction, --pano-size and --neighbour-tiles apply to --layout vigor only")
    info = WRITERS[layout](out, panoramas=panoramas, seed=seed, workers=workers, **options)
    say(f"synth {layout}: {info['panoramas']} panoramas, {info['satellite']} satellite "
               f"tiles over {', '.join(info['cities'])} -> {out}")


@main.command()
@click.option("--dataset", type=click.Choice(PREPARE_DATASETS), required=True,
              help="The raw layout under --root (its config: configs/<dataset>.yaml).")
@click.option("--root", required=True, help="Dataset root: a local path or an fsspec URL.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--workers", default=2, show_default=True, help="LocalCluster worker processes.")
@click.option("--scheduler", default=None, help="Use an existing Dask cluster (tcp://host:8786).")
@click.option("--config", "config_path", default=None, help="A YAML file or a shipped config by name (e.g. vigor-fg2) "
                   "[default: configs/<dataset>.yaml].")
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
@click.option("--dry-run", is_flag=True, help="Read the layout and labels, name what is missing, print the plan "
              "with bytes and time estimated from a few sampled inputs; write nothing.")
@ALLOW_PARTIAL
@click.option("--retry-quarantined/--keep-quarantined", default=True, show_default=True,
              help="On a rerun, redo the shards holding samples quarantined for a transient reason (read_error) "
                   "and their model stages; other shards stay byte-identical.")
def prepare(dataset, root, out, workers, scheduler, config_path, overrides, labels, max_error_rate, stages,
            dinov2_path, depth_path, overwrite, no_progress, dry_run, allow_partial, retry_quarantined) -> None:
    """Preprocess a dataset into sharded WebDataset tars with Parquet indexes and a manifest."""
    overrides = tuple(overrides) + ((f"labels={labels}",) if labels else ())
    run_job(dataset=dataset, root=root, out=out, workers=workers, scheduler=scheduler, config_path=config_path,
            overrides=overrides, max_error_rate=max_error_rate, stages=stages, dinov2_path=dinov2_path,
            depth_path=depth_path, overwrite=overwrite, no_progress=no_progress, dry_run=dry_run,
            allow_partial=allow_partial, retry_quarantined=retry_quarantined)


def run_job(*, dataset: str, root: str, out: str, workers: int, scheduler: str | None, overrides: tuple[str, ...],
            stages: str = "images", config_path: str | None = None, max_error_rate: float | None = None,
            dinov2_path: str | None = None, depth_path: str | None = None, overwrite: bool = False,
            no_progress: bool = False, accept: set[str] | None = None, dry_run: bool = False,
            allow_partial: bool = False, retry_quarantined: bool = True) -> None:
    """Shared body of `prepare` and `build-cvfm`: config, source, the Dask job, the summary."""
    from pipeline.commands.summary import format_summary, no_manifest_line
    from pipeline.prepare.job import prepare as run_prepare
    from pipeline.prepare.sources import read_source
    from pipeline.settings.config import load_config

    config = load_config(dataset, config_path, overrides)
    if max_error_rate is not None:
        config["max_error_rate"] = max_error_rate
    stage_list = tuple(s.strip() for s in stages.split(",") if s.strip())
    for flag, path, stage in (("--dinov2", dinov2_path, "dinov2"), ("--depth-model", depth_path, "height")):
        if path and stage not in stage_list:
            raise click.UsageError(f"{flag} {path} is given but --stages {','.join(stage_list)} does not run the "
                                   f"{stage} stage: add it (--stages {','.join((*stage_list, stage))}) or drop {flag}")
        if path:
            config[stage]["weights"] = path
    source = read_source(dataset, root, config, accept)
    if dry_run:
        from pipeline.commands.preflight import format_plan, preflight

        say(format_plan(preflight(source, config, stage_list, workers)))
        return

    def show_dashboard(client) -> None:
        import importlib.util

        link = getattr(client, "dashboard_link", None) if importlib.util.find_spec("bokeh") else None
        say(f"dask: {client.scheduler.address} "
                   f"dashboard: {link if link else 'unavailable (pip install bokeh)'}", err=True)

    result = run_prepare(source, config, out, workers=workers, scheduler=scheduler,
                         overwrite=overwrite, progress=progress(no_progress), on_client=show_dashboard,
                         stages=stage_list, allow_partial=allow_partial, retry_quarantined=retry_quarantined)
    say(format_summary(result, dataset))
    if source.info.get("accept_list_unmatched"):
        say(f"  accept list: {len(source.info['accept_list_unmatched'])} entries match no pair", err=True)
    if result.manifest_path is None:
        click.echo(f"Error: {no_manifest_line(result)} ({out})", err=True)
        sys.exit(1)


@main.command("build-cvfm")
@click.option("--root", required=True, help="DReSS-D root (local path or fsspec URL).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder (resumed on a rerun).")
@click.option("--max-distance", type=float, default=None, help="Valid-area radius in metres (default 30).")
@click.option("--valid-distance", type=click.Choice(["horizontal", "3d"]), default=None,
              help="How the valid-area radius is measured from the camera centre (default horizontal; "
                   "docs/fidelity.md).")
@click.option("--accept-list", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Keep only these pairs: one key (<City>_<panoid>) or panorama file name a line.")
@click.option("--fields-only", is_flag=True,
              help="Store fields and geometry without the images (the images' files are still checked); "
                   "about 2.3x faster (BENCHMARKS.md). `inspect` then has no pictures to draw on.")
@click.option("--stages", default="images", show_default=True,
              help="Comma-separated, as `prepare`: images,dinov2 caches the features a trained model reads "
                   "(`pipeline predict-matches`).")
@click.option("--dinov2", "dinov2_path", default=None, help="DINOv2 weights folder (Hugging Face layout).")
@click.option("--workers", default=2, show_default=True, help="LocalCluster worker processes.")
@click.option("--scheduler", default=None, help="Use an existing Dask cluster (tcp://host:8786).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a configs/cvfm.yaml key (repeatable), e.g. --set shard_size=200.")
@click.option("--overwrite", is_flag=True, help="Discard earlier output instead of resuming.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
@ALLOW_PARTIAL
def build_cvfm(root, out, max_distance, valid_distance, accept_list, fields_only, stages, dinov2_path, workers,
               scheduler, overrides, overwrite, no_progress, allow_partial) -> None:
    """Build CVFM correspondence fields (ground pixel -> satellite pixel) from DReSS-D depth.

    Panoramas and crops are stored at the model's input sizes (FG2's 714 x 1428 and 630 px at
    0.12 m/px, configs/cvfm.yaml), so a model trained on VIGOR or DReSS-D reads them as they are."""
    from pathlib import Path

    accept = None
    if accept_list:
        accept = {line.strip() for line in Path(accept_list).read_text().splitlines() if line.strip()}
    if max_distance is not None:
        overrides = (*overrides, f"max_distance_m={max_distance}")
    if valid_distance:
        overrides = (*overrides, f"valid_distance={valid_distance}")
    if fields_only:
        overrides = (*overrides, "store_images=false")
    if fields_only and stages != "images":
        raise click.UsageError("--fields-only stores no images, so there is nothing for the model stages to read")
    run_job(dataset="cvfm", root=root, out=out, workers=workers, scheduler=scheduler, overrides=overrides,
            stages=stages, dinov2_path=dinov2_path, overwrite=overwrite, no_progress=no_progress, accept=accept,
            allow_partial=allow_partial)


@main.command()
@click.argument("manifest")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for report.html and its pictures.")
@click.option("--audit", "audit_dir", default=None, type=click.Path(exists=True, file_okay=False),
              help="An `audit-labels` output folder: its table goes into the page.")
@click.option("--thumbnails", default=8, show_default=True, help="Sampled samples to draw (their shards are read).")
def report(manifest: str, out: str, audit_dir: str | None, thumbnails: int) -> None:
    """One self-contained HTML page about a prepared dataset (VIGOR, DReSS-D or CVFM manifest)."""
    from pipeline.commands.report import build_report

    page = build_report(manifest, out, audit_dir, thumbnails)
    say(f"report: {page} (open it in a browser)")


@main.command("audit-labels")
@click.option("--root", required=True, help="Dataset root (local path or fsspec URL); for VIGOR label files "
              "alone are enough.")
@click.option("--dataset", type=click.Choice(LAYOUTS), default="vigor", show_default=True,
              help="vigor: label deltas against the names; dressd: each pair's camera (from its name) against "
                   "its tile's centre (Slice-Loc's camera).")
@click.option("--labels", default="auto", show_default=True, help="VIGOR: auto | corrected | original | <folder>")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for audit.parquet, "
              "summary.csv and a histogram per city.")
def audit_labels_cmd(root: str, dataset: str, labels: str, out: str) -> None:
    """Re-derive labels from the file names' coordinates and compare: VIGOR's deltas, DReSS-D's cameras."""
    from pathlib import Path

    from pipeline.commands.audit_labels import audit_layout, format_table, write_outputs

    audit = audit_layout(dataset, root, labels)
    say(format_table(audit))
    for path in write_outputs(audit, Path(out)):
        say(f"wrote {path}")


@main.command()
@click.argument("manifest")
@click.option("--no-decode", is_flag=True, help="Check sizes and checksums only.")
def verify(manifest: str, no_decode: bool) -> None:
    """Check a dataset's checksums, counts, schema, and that every sample decodes."""
    from pipeline.commands.verify import verify as run_verify

    report = run_verify(manifest, decode=not no_decode, progress=progress())
    stages = ", ".join(f"{stage} {n}" for stage, n in report.stages.items())
    say(f"verify: {report.samples} samples ({stages}), {report.shards} tar files, {report.bytes / 1e6:.1f} MB")
    if not report.ok:
        say(f"FAILED: {len(report.problems)} problem(s); first: {report.problems[0]}", err=True)
        for p in report.problems[1:10]:
            say(f"  also: {p}", err=True)
        sys.exit(1)
    say("OK")


@main.command()
@click.argument("manifest")
@click.option("--key", default=None, help="Sample key (default: the first in the index).")
@click.option("--out", "out_png", required=True, help="PNG to write.")
@click.option("--matches", default=None, help="CVFM only: predicted matches (Parquet) to draw.")
def inspect(manifest: str, key: str | None, out_png: str, matches: str | None) -> None:
    """Draw one sample: panorama with compass marks, satellite crop with camera and north;
    for CVFM, the ground pixels projected onto the satellite image (and matches, if given)."""
    from pipeline.commands.inspect_sample import inspect_cvfm, inspect_images
    from pipeline.storage.dataset import open_dataset

    dataset = open_dataset(manifest)
    key = key or dataset.table("index", columns=["key"])["key"][0].as_py()
    if dataset.description.correspondence:
        meta = inspect_cvfm(dataset, key, out_png, matches)
    else:
        meta = inspect_images(dataset, key, out_png)
    say(f"inspect: {key} ({meta['city']}) -> {out_png}")


@main.command()
@click.option("--out", default="demo", show_default=True, type=click.Path(file_okay=False),
              help="Folder for the world, the dataset, the run and the report.")
@click.option("--panoramas", default=60, show_default=True, help="Cameras of the synthetic world.")
@click.option("--workers", default=2, show_default=True, help="Render and Dask worker processes.")
def demo(out: str, panoramas: int, workers: int) -> None:
    """Synthesize a world, prepare it, verify it, and draw a sample (the main job, end to end)."""
    from pathlib import Path

    from pipeline.commands.demo import run_demo

    run_demo(Path(out), panoramas, workers)


@main.command()
@click.argument("manifest")
@click.option("--to", "dest", required=True, help="Destination folder URL (s3://, gs://, file://, ...).")
def publish(manifest: str, dest: str) -> None:
    """Upload a dataset, verify every shard at the destination, and write the manifest last."""
    from pipeline.commands.publish import publish as run_publish

    info = run_publish(manifest, dest)
    say(f"publish: {info['shards']} shards ({info['reused']} already there), {info['bytes'] / 1e6:.1f} MB "
               f"-> {info['manifest']}")


@main.group()
def models() -> None:
    """Model folders for the prepare stages."""


@models.command("tiny")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for the two model folders.")
@click.option("--seed", default=0, show_default=True, help="Seed of the random initialisation.")
def models_tiny(out: str, seed: int) -> None:
    """Write tiny random-initialised DINOv2 and Depth Anything V2 folders (for tests and demos)."""
    from pipeline.model_stages.models import make_tiny_models

    for name, path in make_tiny_models(out, seed).items():
        say(f"{name}: {path}")


@main.command("evaluate-matches")
@click.option("--cvfm", "manifest", required=True, help="CVFM manifest (from `pipeline build-cvfm`).")
@click.option("--matches", multiple=True, metavar="[LABEL=]PARQUET",
              help="Sparse matches (key, rank, grd_x, grd_y, sat_x, sat_y, score), e.g. from `pipeline "
                   "predict-matches`; repeat to compare methods in one table (label: the file's stem).")
@click.option("--dense", multiple=True, metavar="[LABEL=]NPZ",
              help="Dense maps: .npz with one (h, w, 2) satellite-pixel field per key on the pair's depth grid "
                   "(NaN = no prediction); repeatable.")
@click.option("--n-matches", type=int, default=30, show_default=True, help="Top-N matches per pair.")
@click.option("--topk-table", is_flag=True, help="Also N = 10, 20, ..., 100 (supplementary Tab. top-k).")
@click.option("--out-csv", default=None,
              help="Write method,n_matches,pct_5px,pct_10px,pct_15px,valid,recall_15px,predictions.")
def evaluate_matches(manifest, matches, dense, n_matches, topk_table, out_csv) -> None:
    """Score matches on CVFM: % correct within 5/10/15 satellite px, and Valid (paper Tab. 3)."""
    from pipeline.commands.evaluate_matches import TOPK_TABLE, evaluate, format_table, write_csv

    if not matches and not dense:
        raise click.UsageError("give --matches and/or --dense")
    n_values = tuple(sorted({n_matches, *TOPK_TABLE})) if topk_table else (n_matches,)
    scores, info = evaluate(manifest, matches, dense, n_values)
    say(format_table(scores, info))
    if out_csv:
        write_csv(out_csv, scores, info)
        say(f"csv: {out_csv}")


@main.command("predict-matches")
@click.option("--cvfm", "manifest", required=True, help="CVFM manifest (`pipeline build-cvfm --stages images,dinov2`).")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False), help="A run's last.pt.")
@click.option("--out", "out_path", required=True,
              help="Parquet of sparse matches (key, rank, grd_x, grd_y, sat_x, sat_y, score); with --dense an .npz.")
@click.option("--n-matches", type=click.IntRange(1), default=30, show_default=True, help="Top-N matches per pair.")
@click.option("--per-ground-cell", "policy", type=click.Choice(["all", "unique-ground"]), default="all",
              show_default=True, help="all: the N largest refined probabilities (a ground cell may repeat); "
                                      "unique-ground: each ground cell's best satellite cell, then the N best.")
@click.option("--ransac", is_flag=True,
              help="Dense: the pose from RANSAC (the paper's -Ransac rows); sparse matches do not use the pose.")
@click.option("--key", "keys", multiple=True, help="Only these pairs (repeatable; default: all).")
@click.option("--dinov2", "dinov2_path", default=None,
              help="Online backbone: DINOv2 folder run on the stored images (default: the cached tokens).")
@click.option("--dense", is_flag=True, help="Dense maps: every depth-grid pixel projected with the predicted pose.")
@click.option("--depth-model", "depth_path", default=None,
              help="Dense: Depth Anything V2 folder, run on the panoramas.")
@click.option("--ground-depth", default=None,
              help="Dense: .npz of depth-model outputs per key over the stored panorama (instead of --depth-model).")
@click.option("--depth-convention", type=click.Choice(["auto", "disparity", "depth"]), default="auto",
              show_default=True, help="Dense: disparity (relative models) or metric depth; auto reads the model.")
@click.option("--max-depth", "max_depth_m", type=float, default=35.0, show_default=True,
              help="Dense: drop points farther than this from the camera (3-D, metres).")
@click.option("--batch-size", type=click.IntRange(1), default=4, show_default=True, help="Pairs per forward pass.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
def predict_matches_cmd(manifest, checkpoint, out_path, n_matches, policy, ransac, keys, dinov2_path, dense,
                        depth_path, ground_depth, depth_convention, max_depth_m, batch_size, no_progress) -> None:
    """A trained model's matches on CVFM pairs: sparse top-N (paper Tab. 3) or dense maps (supplementary)."""
    from pipeline.commands.predict_matches import PredictOptions, predict, write_dense, write_sparse

    opts = PredictOptions(n_matches=n_matches, policy=policy, ransac=ransac, keys=tuple(keys), dinov2=dinov2_path,
                          dense=dense, depth_model=depth_path, ground_depth=ground_depth,
                          depth_convention=depth_convention, max_depth_m=max_depth_m, batch_size=batch_size)
    rows, fields, summary = predict(manifest, checkpoint, opts, progress=progress(no_progress))
    if dense:
        write_dense(out_path, fields)
        say(f"dense: {summary['pairs']} pairs, {summary['dense_predictions']} correspondences "
                   f"(depth {summary['convention']}, median scale {summary['median_scale']:.4g} m per unit) "
                   f"-> {out_path}")
    else:
        write_sparse(out_path, rows, summary)
        say(f"sparse: {summary['pairs']} pairs x {n_matches} matches ({policy}, solver {summary['solver']}) "
                   f"-> {out_path}")


VARIANTS = {"viewbridge": (),  # the paper's model: Surface Model (accumulated), SimRefiner, height loss
            "fg2": ("model.surface=fg2", "model.dustbin=scalar", "model.refiner=false", "train.use_height_loss=false")}


def online_backbone(overrides: tuple[str, ...], dinov2_path: str | None) -> tuple[str, ...]:
    """``--set`` overrides plus those that ``--dinov2 PATH`` stands for."""
    if not dinov2_path:
        return overrides
    return (*overrides, "backbone.source=online", f"backbone.weights={dinov2_path}")


@main.command("train")
@click.option("--manifest", required=True, help="Prepared dataset with cached DINOv2 features.")
@click.option("--split", default="same_area/train", show_default=True,
              help="<protocol>/<role> of the manifest: same_area or cross_area, train / val / test.")
@click.option("--config", "config_path", default=None,
              help="Training config: a YAML file or a shipped name (tiny, quick, wide; default train/vigor).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="e.g. --set train.epochs=5")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder (resumes from last.pt).")
@click.option("--dinov2", "dinov2_path", default=None,
              help="Online backbone: compute DINOv2 tokens from the streamed images with this local folder "
                   "(default: the dataset's cached tokens).")
@click.option("--variant", type=click.Choice(["viewbridge", "fg2"]), default="viewbridge", show_default=True,
              help="fg2: the baseline of the paper's tables, FG2's model (height layers fused by their softmax "
                   "weights, the argmax layer as the height; one dustbin score; no SimRefiner, no height loss) "
                   "trained by the same recipe.")
@click.option("--allow-other-dataset", is_flag=True,
              help="Resume OUT/last.pt although it was trained on another dataset (another manifest sha256).")
@click.option("--approximate-roll", is_flag=True,
              help="With stream.orientation unknown / 20 / 30 on cached tokens: roll the token columns (an "
                   "approximation; FG2 rolls pixels before DINOv2, which --dinov2 does). Recorded in the checkpoint.")
def train_cmd(manifest, split, config_path, overrides, out, dinov2_path, variant, allow_other_dataset,
              approximate_roll) -> None:
    """Train ViewBridge from streamed shards (DDP under torchrun; exact resume from OUT/last.pt)."""
    from pipeline.commands.training import run_train, train_config

    cfg = train_config(config_path, (*VARIANTS[variant], *online_backbone(overrides, dinov2_path)))
    metrics = run_train(manifest, split, cfg, out, log=click.echo, allow_other_dataset=allow_other_dataset,
                        approximate_roll=approximate_roll)
    say(f"train: done -> {out}/last.pt, log {out}/train_log.csv, plot {out}/loss.png {metrics}")


@main.command("evaluate")
@click.option("--manifest", required=True, help="Prepared dataset (manifest.json path or URL).")
@click.option("--split", default=("same_area/test",), show_default=True, multiple=True,
              help="<protocol>/<role> to evaluate (repeatable).")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False), help="A run's last.pt.")
@click.option("--orientation", default=("known",), multiple=True, show_default=True,
              help="known | unknown | 20 | 30 (repeatable)")
@click.option("--ransac", is_flag=True,
              help="Also evaluate with RANSAC (100 x 256 pairs; inliers within model.ransac_threshold_m).")
@click.option("--config", "config_path", default=None,
              help="Training config: a YAML file or a shipped name (tiny, quick, wide; default train/vigor).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a training config key.")
@click.option("--out-csv", default=None,
              help="split,orientation,ransac,solver,roll,n,loc_fg2_mean_m (FG2's |t_hat - t|),loc_fg2_median_m,"
                   "loc_mean_m (the camera's |c_hat - c|),...")
@click.option("--out", "out_dir", default=None, help="Folder for per-sample results and a picture.")
@click.option("--dinov2", "dinov2_path", default=None,
              help="Online backbone: DINOv2 folder run on the streamed images; rotated protocols (unknown, "
                   "20, 30) need it, as the paper rolls pixels before the backbone.")
@click.option("--approximate-roll", is_flag=True,
              help="Rotated protocols without --dinov2: roll the cached token columns instead (an approximation; "
                   "rows say token-roll).")
def evaluate_cmd(manifest, split, checkpoint, orientation, ransac, config_path, overrides, out_csv,
                 out_dir, dinov2_path, approximate_roll) -> None:
    """Localization errors (metres, degrees), mean and median, in the layout of the paper's tables."""
    from pipeline.commands.training import evaluate_protocols, format_results, train_config, write_results_csv

    cfg = train_config(config_path, online_backbone(overrides, dinov2_path))
    rows = evaluate_protocols(manifest, split, checkpoint, orientation, ransac, cfg, out_dir, approximate_roll)
    say(format_results(rows))
    if out_csv:
        write_results_csv(out_csv, rows)
        say(f"csv: {out_csv}")


@main.group("config")
def config_group() -> None:
    """The shipped configs, every key with its meaning."""


@config_group.command("show")
@click.argument("name", default="vigor")
@click.option("--resolved", is_flag=True, help="Print the merged settings as YAML instead of the commented files.")
def config_show(name: str, resolved: bool) -> None:
    """Print config NAME (vigor, dressd, cvfm, vigor-fg2, train/vigor, tiny, ... or a path) with the
    comments that say what each key means, then each file it extends."""
    import yaml

    from pipeline.settings.config import config_chain, read_config_file
    from pipeline.settings.config_schema import ConfigError

    try:
        chain = config_chain(name)  # a dataset config (vigor is the dataset's; train/vigor the trainer's)
    except ConfigError:
        chain = config_chain(name, "train")  # tiny, quick, wide
    if resolved:
        say(yaml.safe_dump(read_config_file(chain[0]), sort_keys=False).rstrip())
        return
    for path in chain:
        say(f"# ---- {path.name} ({path})\n{path.read_text().rstrip()}")


def _verbosity_after_the_command(ctx: click.Context, param: click.Parameter, value) -> None:
    """``-v`` / ``-q`` given after a command name (``pipeline prepare ... -v``) mean what they mean before it."""
    if value:
        configure(-1 if param.name == "quiet_here" else max(verbosity(), 0) + int(value))


def _add_verbosity_options(group: click.Group) -> None:
    for command in group.commands.values():
        if isinstance(command, click.Group):
            _add_verbosity_options(command)
        command.params += [
            click.Option(["-v", "--verbose", "verbose_here"], count=True, expose_value=False,
                         callback=_verbosity_after_the_command, help="As `pipeline -v`: info logs; -vv debug."),
            click.Option(["-q", "--quiet", "quiet_here"], is_flag=True, expose_value=False,
                         callback=_verbosity_after_the_command, help="As `pipeline -q`: errors only.")]


_add_verbosity_options(main)


CREDENTIAL_ERRORS = ("NoCredentialsError", "PartialCredentialsError", "NoAuthTokenError", "DefaultCredentialsError")


def storage_refusal(err: BaseException) -> str | None:
    """One line for an object store or file system that refused us (no credentials, no access, no
    such file): the user's to fix, not a bug. None for anything else."""
    name = type(err).__name__
    if name in CREDENTIAL_ERRORS:
        return (f"{err} ({name}): the object store needs credentials; for S3 set AWS_PROFILE, or "
                "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (and AWS_ENDPOINT_URL for a store that is not AWS)")
    if isinstance(err, PermissionError):
        return f"permission denied: {err}"
    if isinstance(err, FileNotFoundError):
        return f"not found: {err}"
    return None


def report_unexpected(err: BaseException) -> int:
    """Print one line for an exception that is no UserError; the exit code: 1 for a storage refusal,
    ``INTERNAL_ERROR`` for a bug (its traceback under -v)."""
    import traceback

    if (message := storage_refusal(err)) is not None:
        click.echo(f"Error: {message}", err=True)
        return 1
    if verbosity() > 0:
        traceback.print_exc()
    first = (str(err).splitlines() or [""])[0][:200]
    click.echo(f"Error: internal error, a bug ({type(err).__name__}: {first}); please report it with "
               "the output of the same command run with -v", err=True)
    return INTERNAL_ERROR


def entry() -> None:
    """The console script: run a command, then leave through ``os._exit``.

    Commands close what they open (clusters, files, servers) before they return. Native libraries
    loaded together here (torch, pyarrow, OpenCV) can abort at interpreter teardown, intermittently
    and under load ("terminate called without an active exception"); exiting directly after the
    command, with the streams flushed, keeps the exit code the command chose.
    """
    import os

    from viewbridge.errors import UserError

    code = 0
    try:
        main(standalone_mode=False)
    except click.exceptions.Exit as err:
        code = err.exit_code
    except click.ClickException as err:
        err.show()
        code = err.exit_code
    except UserError as err:  # bad input or settings: the message says what and where, no traceback
        click.echo(f"Error: {err}", err=True)
        code = 1
    except (click.Abort, KeyboardInterrupt):
        click.echo("Aborted!", err=True)
        code = 130
    except SystemExit as err:
        code = err.code if isinstance(err.code, int) else (0 if err.code is None else 1)
    except BaseException as err:  # noqa: BLE001 - a storage refusal is the user's to fix; anything else a bug
        code = report_unexpected(err)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)
