"""Manifests: build (written last), load from any fsspec URL, validate against the schema."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import fsspec
import jsonschema

import pipeline
from pipeline.records import SPLIT_NAMES
from pipeline.remote import check_relative_url

FORMAT = "viewbridge-shards/1"
SCHEMA_PATH = Path(__file__).resolve().parents[1] / "manifests" / "manifest.schema.json"
INDEX_COLUMNS = ["key", "shard", "group", "city", "lat", "lon", "cam_x", "cam_y", "gsd", "yaw"]

IMAGE_FIELDS = {
    "json": {"meaning": "the sample's metadata: the same fields as its index.parquet row",
             "codec": "utf-8 JSON object", "stage": "images"},
    "pano.jpg": {"meaning": "north-aligned equirectangular panorama at the configured model size; "
                            "azimuth = (x/W - 0.5)*360 deg clockwise from north (+ yaw)",
                 "codec": "JPEG, BGR when decoded by OpenCV", "frame": "panorama pixels",
                 "stage": "images"},
    "sat": {"meaning": "north-up satellite crop resampled to `gsd` m/px about the source tile's "
                       "centre; the camera is at (cam_x, cam_y); pixels outside "
                       "sat_valid_{x0,y0,x1,y1} are black padding",
            "frame": "satellite pixels, origin at the top-left corner", "stage": "images"},
}


class ManifestError(ValueError):
    pass


def build_manifest(config: dict, chash: str, source: dict, markers: list[dict], counts: dict,
                   by_reason: dict) -> dict:
    """The manifest of the shards described by ``markers`` (in plan order)."""
    shards = [{"url": m["shard"], "name": m["name"], "nsamples": m["nsamples"], "bytes": m["bytes"],
               "sha256": m["sha256"], "group": m["group"], "stage": m["stage"]}
              for m in markers if m["shard"]]
    groups = sorted({s["group"] for s in shards})
    splits = {name: [g for g in groups if _in_split(g, name)] for name in SPLIT_NAMES}
    per_member: Counter = Counter()
    for m in markers:
        per_member.update(m["bytes_by_member"])
    written = max(counts["written"], 1)
    sat_ext = f"sat.{config['sat']['codec']}"
    fields = {k: v for k, v in IMAGE_FIELDS.items() if k != "sat"}
    fields[sat_ext] = {**IMAGE_FIELDS["sat"], "codec": config["sat"]["codec"].upper()}
    return {
        "format": FORMAT, "dataset": config["dataset"], "config": config, "config_hash": chash,
        "code_version": pipeline.__version__, "source": source, "fields": fields,
        "stages": ["images"], "shards": shards, "splits": splits,
        "counts": {**counts, "by_reason": by_reason},
        "bytes_per_sample": {k: round(v / written, 1) for k, v in sorted(per_member.items())},
    }


def _in_split(group: str, split: str) -> bool:
    """Group names read '<City>-sa_<role>-ca_<role>'."""
    protocol, role = split.split("/")
    tag = {"same_area": "sa", "cross_area": "ca"}[protocol]
    return f"-{tag}_{role}" in f"-{group.split('-', 1)[1]}"


def load_manifest(url: str, allow_unsafe: bool = False) -> dict:
    """Read and schema-check a manifest from a path or fsspec URL.

    Shard URLs must be relative to the manifest and stay inside its folder (no ``pipe:``, no
    absolute paths, no ``..``) unless ``allow_unsafe``.
    """
    try:
        with fsspec.open(url, "rb") as f:
            manifest = json.loads(f.read())
    except FileNotFoundError:
        raise ManifestError(f"{url}: manifest not found (a dataset exists only once its "
                            "manifest.json is written)") from None
    except json.JSONDecodeError as err:
        raise ManifestError(f"{url}: not valid JSON ({err})") from None
    checked = json.loads(json.dumps(manifest))
    for shard in checked.get("shards", []) if isinstance(checked.get("shards"), list) else []:
        if not allow_unsafe and isinstance(shard, dict) and "url" in shard:
            check_relative_url(str(shard["url"]), url)
        shard["url"] = "checked.tar"
    validate(checked, url)
    return manifest


def validate(manifest: dict, url: str = "manifest") -> None:
    schema = json.loads(SCHEMA_PATH.read_text())
    try:
        jsonschema.validate(manifest, schema)
    except jsonschema.ValidationError as err:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise ManifestError(f"{url}: schema violation at {where}: {err.message}") from None


def shard_url(manifest_url: str, relative: str) -> str:
    """Absolute URL of a shard named relative to the manifest."""
    base = manifest_url.rsplit("/", 1)[0] if "/" in manifest_url else "."
    return f"{base}/{relative}"
