"""The end-of-job summary a person reads."""

from __future__ import annotations

from pipeline.prepare.sources.common import missing_split_lines
from pipeline.settings.datasets import dataset_kind


def format_summary(result, dataset: str) -> str:
    c = result.counts
    processed = result.info.get("processed_samples", 0)
    rate = f"{processed / max(result.seconds, 1e-9):.1f} samples/s" if processed else "no images rebuilt"
    lines = [
        f"prepare {dataset}: {c['written']} written, {c['quarantined']} quarantined, "
        f"{c['input']} input",
        f"  shards: {result.shards_done} built, {result.shards_kept} kept from an earlier run",
        f"  bytes:  {result.bytes_written / 1e6:.1f} MB in images-stage shards"
        + (f", {stage_bytes / 1e6:.1f} MB in model-stage shards" if (stage_bytes := result.info.get("stage_bytes"))
           else ""),
        f"  time:   {result.seconds:.1f} s processing ({rate}) + {result.startup_seconds:.1f} s cluster start-up",
    ]
    if result.by_reason:
        lines.append("  quarantined by reason:")
        width = max(len(r) for r in result.by_reason)
        lines += [f"    {r:<{width}}  {n}" for r, n in result.by_reason.items()]
    store = result.info.get("storage")
    if store:
        kind = dataset_kind(dataset)
        lines.append("  storage per sample" + (f", and for {kind.full_size_text}:" if kind.full_size else ":"))
        for stage, b in store["bytes_per_sample_by_stage"].items():
            full = f"   ~{b * kind.full_size / 1e9:.1f} GB" if kind.full_size else ""
            lines.append(f"    {stage:<8} {b / 1e3:9.1f} kB{full}")
    if result.info.get("missing_cities"):
        lines.append(f"  absent cities: {', '.join(result.info['missing_cities'])}")
    if result.info.get("missing_splits"):
        lines.append(f"  absent protocol splits: {', '.join(result.info['missing_splits'])}")
    if result.info.get("stale_stages"):
        lines.append(f"  left out, made from other images: {', '.join(result.info['stale_stages'])} "
                     "(rerun with --stages images," + ",".join(result.info["stale_stages"]) + ")")
    lacking = missing_split_lines(result.info)
    if lacking:
        lines.append("  split files missing (--allow-partial): " + "; ".join(lacking))
    if result.manifest_path:
        lines.append(f"  manifest: {result.manifest_path}")
    return "\n".join(lines)


def no_manifest_line(result) -> str:
    """The one-line error of a job whose quarantine rate is over ``max_error_rate``."""
    return (f"NO MANIFEST: error rate {result.info['error_rate']:.1%} is above max_error_rate; "
            "see quarantine.parquet")
