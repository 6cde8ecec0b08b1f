"""Manifests: build (written last), load from any fsspec URL, validate against the schema."""

from __future__ import annotations

import hashlib
import json
from collections import Counter

import jsonschema

from pipeline.datasets import DATASETS, dataset_kind
from pipeline.provenance import code_version
from pipeline.records import SPLIT_NAMES
from pipeline.remote import NotRegularFileError, RemoteReadError, check_relative_url, read_url
from pipeline.resources import SCHEMA_PATH
from viewbridge.errors import UserError

FORMAT = "viewbridge-shards/1"
MAX_MANIFEST_BYTES = 256 << 20  # read at most this much (+1) of a manifest: an endless body is refused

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


CVFM_FIELD = {
    "meaning": "CVFM correspondence field: depth pixel (i, j) is the ground point ((j + 0.5) W / w, "
               "(i + 0.5) H / h) of the stored panorama (w, h = depth_width, depth_height; W, H = "
               "pano_width, pano_height); (sat_x_dpx, sat_y_dpx)[i, j] is its point in the stored satellite "
               "crop in tenths of a pixel; valid[i, j] = 1 where the depth is a hit, the distance from the camera "
               "centre (valid_distance: horizontal or 3d) is <= max_distance_m and the point is inside the crop "
               "(the valid area)",
    "codec": "npz: sat_x_dpx, sat_y_dpx int16 (h, w), valid uint8 (h, w)", "frame": "satellite pixels",
    "stage": "images",
}


class ManifestError(UserError):
    pass




def stage_fields(stage: str, markers: list[dict]) -> dict:
    """`fields` entries of a model stage (its own description), with what made them, as its commit
    markers recorded it (a stage carried over from an earlier run keeps its facts)."""
    from pipeline.model_stages import model_stage

    first = markers[0]
    common = {"stage": stage, "model": first["weights"], "weights_sha256": first["weights_sha256"],
              "config_hash": first["config_hash"]}
    return model_stage(stage).describe(first["section"], common, markers)


def bytes_per_sample(markers: list[dict], stage_markers: dict[str, list[dict]], written: int) -> dict:
    per: Counter = Counter()
    for m in markers + [m for ms in stage_markers.values() for m in ms]:
        per.update(m["bytes_by_member"])
    return {k: round(v / max(written, 1), 1) for k, v in sorted(per.items())}


def storage(markers: list[dict], stage_markers: dict[str, list[dict]], written: int) -> dict:
    """Bytes per sample per stage, and the estimate for the full VIGOR (positives only)."""
    stages = {"images": markers, **stage_markers}
    per_stage = {s: sum(m["bytes"] for m in ms) / max(written, 1) for s, ms in stages.items()}
    vigor = DATASETS["vigor"].full_size
    return {"bytes_per_sample_by_stage": {s: round(v, 1) for s, v in per_stage.items()},
            "full_vigor_estimate_gb": {s: round(v * vigor / 1e9, 1) for s, v in per_stage.items()}}


def image_fields(config: dict) -> dict:
    """The images stage's members: json always; the images unless a fields-only CVFM build."""
    if not config.get("store_images", True):
        return {"json": IMAGE_FIELDS["json"]}
    fields = {k: v for k, v in IMAGE_FIELDS.items() if k != "sat"}
    fields[f"sat.{config['sat']['codec']}"] = {**IMAGE_FIELDS["sat"], "codec": config["sat"]["codec"].upper()}
    return fields


def build_manifest(config: dict, chash: str, source: dict, markers: list[dict], counts: dict,
                   by_reason: dict, stage_markers: dict[str, list[dict]] | None = None) -> dict:
    """The manifest of the shards described by ``markers`` (images, in plan order) and stages."""
    stage_markers = {s: ms for s, ms in (stage_markers or {}).items() if ms}  # a stage with no shard says nothing
    entries = []
    for m in markers + [m for ms in stage_markers.values() for m in ms]:
        for k, part in enumerate(m["parts"]):
            entry = {**part, "name": m["name"], "group": m["group"], "stage": m["stage"]}
            if len(m["parts"]) > 1:
                entry["part"] = k
            if k == 0 and m.get("missing_keys"):
                entry["missing_keys"] = m["missing_keys"]
            entries.append(entry)
    groups = sorted({s["group"] for s in entries})
    splits = {name: [g for g in groups if _in_split(g, name)] for name in SPLIT_NAMES}
    fields = image_fields(config)
    if dataset_kind(config["dataset"]).correspondence:
        fields["cvfm.npz"] = CVFM_FIELD
    for stage, ms in stage_markers.items():
        fields.update(stage_fields(stage, ms))
    config = {**config, **{stage: ms[0]["section"] for stage, ms in stage_markers.items()}}  # what made each stage
    return {
        "format": FORMAT, "dataset": config["dataset"], "config": config, "config_hash": chash,
        "code_version": code_version(), "source": source, "fields": fields,
        "stages": ["images", *stage_markers], "shards": entries, "splits": splits,
        "counts": {**counts, "by_reason": by_reason},
        "bytes_per_sample": bytes_per_sample(markers, stage_markers, counts["written"]),
        "storage": storage(markers, stage_markers, counts["written"]),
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
    return read_manifest(url, allow_unsafe)[0]


def read_manifest(url: str, allow_unsafe: bool = False) -> tuple[dict, str]:
    """(the checked manifest, the sha256 of its bytes): :func:`load_manifest` with the digest that
    checkpoints and result files record as the dataset's identity."""
    try:
        raw = read_url(url, max_bytes=MAX_MANIFEST_BYTES)
        if len(raw) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"{url}: larger than {MAX_MANIFEST_BYTES} bytes; not a manifest")
        manifest = json.loads(raw)
    except FileNotFoundError:
        raise ManifestError(f"{url}: manifest not found (a dataset exists only once its "
                            "manifest.json is written)") from None
    except (RemoteReadError, NotRegularFileError) as err:  # after every retry; a FIFO or device
        raise ManifestError(f"{url}: manifest could not be read ({err})") from None
    except ValueError as err:  # bad JSON, bad UTF-8
        raise ManifestError(f"{url}: not valid JSON ({str(err).splitlines()[0][:200]})") from None
    except RecursionError:
        raise ManifestError(f"{url}: not valid JSON (nested too deeply)") from None
    except OSError as err:  # a folder, no permission, a server that keeps failing (after retries)
        raise ManifestError(f"{url}: manifest could not be read ({err})") from None
    if not isinstance(manifest, dict):
        raise ManifestError(f"{url}: schema violation at (top level): expected a JSON object, found "
                            f"{type(manifest).__name__}")
    checked = json.loads(json.dumps(manifest))
    for shard in checked.get("shards", []) if isinstance(checked.get("shards"), list) else []:
        if isinstance(shard, dict) and "url" in shard:
            if not allow_unsafe:
                check_relative_url(str(shard["url"]), url)
            shard["url"] = "checked.tar"
    tables = checked.get("tables", {})
    if not allow_unsafe and isinstance(tables, dict):
        for value in tables.values():
            check_relative_url(str(value), url)
    validate(checked, url)
    return manifest, hashlib.sha256(raw).hexdigest()


def manifest_schema() -> dict:
    """The manifest's JSON schema, its ``dataset`` enum from the dataset descriptions
    (``pipeline/datasets.py``; a test keeps the published file's enum equal to it)."""
    schema = json.loads(SCHEMA_PATH.read_text())
    schema["properties"]["dataset"]["enum"] = list(DATASETS)
    return schema


def validate(manifest: dict, url: str = "manifest") -> None:
    schema = manifest_schema()
    try:
        jsonschema.validate(manifest, schema)
    except jsonschema.ValidationError as err:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        message = err.message.splitlines()[0][:200]
        raise ManifestError(f"{url}: schema violation at {where}: {message}") from None


TABLES = ("index", "quarantine")


def table_url(manifest_url: str, manifest: dict, name: str) -> str:
    """URL of a dataset table (``index`` or ``quarantine``): where the manifest's ``tables`` says
    (a published copy's content-addressed path), else ``<name>.parquet`` beside the manifest."""
    return shard_url(manifest_url, manifest.get("tables", {}).get(name, f"{name}.parquet"))


def shard_url(manifest_url: str, relative: str) -> str:
    """Absolute URL of a shard named relative to the manifest."""
    base = manifest_url.rsplit("/", 1)[0] if "/" in manifest_url else "."
    return f"{base}/{relative}"
