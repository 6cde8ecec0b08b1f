"""The manifest a prepare job writes (last): the images stage's fields and each model stage's own
description, shard entries from the commit markers, split groups, counts, storage per sample, and
what made it (config, config hash, code version). Reading and checking a manifest is
``pipeline.storage.manifest``'s."""

from __future__ import annotations

from collections import Counter

from pipeline.model_stages import model_stage
from pipeline.settings.datasets import DATASETS, dataset_kind
from pipeline.storage.manifest import FORMAT
from pipeline.storage.provenance import code_version
from pipeline.storage.records import SPLIT_NAMES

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



def stage_fields(stage: str, markers: list[dict]) -> dict:
    """`fields` entries of a model stage (its own description), with what made them, as its commit
    markers recorded it (a stage carried over from an earlier run keeps its facts)."""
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


