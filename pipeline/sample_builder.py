"""One sample: read its raw files, run the image stages, encode the tar members."""

from __future__ import annotations

import json

import fsspec

from pipeline import imageio
from pipeline.records import BadInput, QuarantineRow, Sample
from pipeline.stages.panorama import align_panorama
from pipeline.stages.satellite import gsd_crop


def read_bytes(path: str) -> bytes:
    """The file's bytes; a missing or unreadable file becomes BadInput."""
    try:
        with fsspec.open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise BadInput("missing_file", f"{path}: file not found") from None
    except OSError as err:
        raise BadInput("read_error", f"{path}: {err}") from None


def build_members(sample: Sample, config: dict) -> tuple[dict, list[tuple[str, bytes]]]:
    """(index row without 'shard', tar members) for one sample; raises BadInput."""
    pano_cfg, sat_cfg = config["pano"], config["sat"]
    src_pano_hw = tuple(config["source_sizes"]["pano"])
    dst_hw = (pano_cfg["height"], pano_cfg["width"])
    reduce = imageio.jpeg_scale_for(src_pano_hw, dst_hw)
    pano = imageio.decode(read_bytes(sample.pano_path), sample.pano_path, src_pano_hw, reduce)
    pano, yaw = align_panorama(pano, sample.yaw, dst_hw)
    tile = imageio.decode(read_bytes(sample.sat_path), sample.sat_path,
                          tuple(config["source_sizes"]["sat"]))
    scale = tile.shape[1] / config["source_sizes"]["sat"][1]
    crop = gsd_crop(tile, sample.src_gsd, (sample.cam_x_src * scale, sample.cam_y_src * scale),
                    sat_cfg["size"], sat_cfg["gsd"])
    codec = sat_cfg["codec"]
    row = {
        "key": sample.key, "group": sample.group, "city": sample.city,
        "lat": sample.lat, "lon": sample.lon, "cam_x": crop.cam_x, "cam_y": crop.cam_y,
        "gsd": crop.gsd, "yaw": yaw,
        "pano_name": sample.pano_name, "sat_name": sample.sat_name, "sat_index": sample.sat_index,
        "same_area": sample.roles.get("same_area", ""), "cross_area": sample.roles.get("cross_area", ""),
        "pano_height": dst_hw[0], "pano_width": dst_hw[1], "sat_size": sat_cfg["size"],
        "sat_valid_x0": crop.valid_box[0], "sat_valid_y0": crop.valid_box[1],
        "sat_valid_x1": crop.valid_box[2], "sat_valid_y1": crop.valid_box[3],
        "src_cam_x": sample.cam_x_src, "src_cam_y": sample.cam_y_src, "src_gsd": sample.src_gsd,
    }
    members = [
        ("pano.jpg", imageio.encode(pano, "jpg", pano_cfg["jpeg_quality"])),
        (f"sat.{codec}", imageio.encode(crop.image, codec, sat_cfg["jpeg_quality"],
                                        sat_cfg["png_level"])),
    ]
    return row, members


def sample_json(row: dict) -> bytes:
    return json.dumps(row, sort_keys=True).encode()


def quarantine_from(sample: Sample, err: BadInput) -> QuarantineRow:
    return QuarantineRow(sample.key, err.detail.split(": ", 1)[0], err.reason, err.detail)
