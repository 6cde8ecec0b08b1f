"""One sample: read its raw files, run the image stages, encode the tar members."""

from __future__ import annotations

import math

from pipeline.prepare import source_images
from pipeline.prepare.source_images import decode_depth
from pipeline.settings.datasets import dataset_kind
from pipeline.stages import cvfm
from pipeline.stages.panorama import align_panorama, residual_yaw
from pipeline.stages.satellite import (
    covered_box,
    crop_geometry,
    mosaic_coverage,
    mosaic_crop,
    mosaic_owners,
    mosaic_plan,
    warp_crop,
)
from pipeline.storage.depth import PRESETS
from pipeline.storage.members import encode_member
from pipeline.storage.records import BadInput, QuarantineRow, Sample
from pipeline.storage.remote import NotRegularFileError, RemoteReadError, read_url
from viewbridge import geometry

MAX_INPUT_BYTES = 256 << 20  # a raw image or label side file larger than this is not an input (bad_size)


def read_bytes(path: str, max_bytes: int = MAX_INPUT_BYTES) -> bytes:
    """The file's bytes, transient failures retried (pipeline.storage.remote); a missing, unreadable,
    irregular (FIFO, device) or oversized file becomes BadInput after reading at most
    ``max_bytes`` + 1 bytes."""
    try:
        data = read_url(path, max_bytes=max_bytes)
    except FileNotFoundError:
        raise BadInput("missing_file", f"{path}: file not found") from None
    except NotRegularFileError as err:
        raise BadInput("not_a_file", str(err)) from None
    except (OSError, RemoteReadError) as err:
        raise BadInput("read_error", f"{path}: {err}") from None
    if len(data) > max_bytes:
        raise BadInput("bad_size", f"{path}: larger than {max_bytes} bytes; not a dataset file")
    return data


def build_members(sample: Sample, config: dict, with_images: bool = True
                  ) -> tuple[dict, list[tuple[str, bytes]]]:
    """(index row without 'shard', tar members) for one sample; raises BadInput.

    Without images the files are still read and their headers checked (completeness, size), and
    the row carries the same geometry: the stored images' coordinates do not depend on pixels.
    """
    pano_cfg, sat_cfg = config["pano"], config["sat"]
    src_pano_hw, src_sat_hw = tuple(config["source_sizes"]["pano"]), tuple(config["source_sizes"]["sat"])
    dst_hw = (pano_cfg["height"], pano_cfg["width"])
    pano_bytes, tile_bytes = read_bytes(sample.pano_path), read_bytes(sample.sat_path)
    if with_images:
        pano = source_images.decode(pano_bytes, sample.pano_path, src_pano_hw,
                                    source_images.jpeg_scale_for(src_pano_hw, dst_hw))
        pano, yaw = align_panorama(pano, sample.yaw, dst_hw)
        tile = source_images.decode(tile_bytes, sample.sat_path, src_sat_hw)
        tile_hw = tile.shape[:2]
    else:
        source_images.header_size(pano_bytes, sample.pano_path, src_pano_hw)
        yaw = residual_yaw(sample.yaw, src_pano_hw[1])
        tile_hw = source_images.header_size(tile_bytes, sample.sat_path, src_sat_hw)
    cam_src, src_gsd = satellite_geometry(sample, tile_hw)
    shift = split_shift(sample, sat_cfg)
    crop = crop_geometry(tile_hw[1], src_gsd, cam_src, sat_cfg["size"], crop_gsd(sat_cfg, src_gsd, tile_hw), shift)
    neighbours = sample.extra.get("neighbours", [])  # sat.fill: mosaic (VIGOR's tile grid)
    if neighbours:
        plan = mosaic_plan(crop, tile_hw[1], [(dx, dy) for _, dx, dy in neighbours])
        owners = mosaic_owners(plan)  # only the tiles that give pixels are read
        neighbours, plan = [neighbours[i] for i in owners], [plan[0], *(plan[i + 1] for i in owners)]
        covered = mosaic_coverage(plan)
        valid_box, real = covered_box(covered), float(covered.mean())
    else:
        valid_box = crop.valid_box
        real = (valid_box[2] - valid_box[0]) * (valid_box[3] - valid_box[1]) / crop.size**2
    row = {
        "key": sample.key, "group": sample.group, "city": sample.city,
        "lat": sample.lat, "lon": sample.lon, "cam_x": crop.cam_x, "cam_y": crop.cam_y,
        "gsd": crop.gsd, "yaw": yaw,
        "pano_name": sample.pano_name, "sat_name": sample.sat_name, "sat_index": sample.sat_index,
        "same_area": sample.roles.get("same_area", ""), "cross_area": sample.roles.get("cross_area", ""),
        "pano_height": dst_hw[0], "pano_width": dst_hw[1], "sat_size": sat_cfg["size"],
        "sat_valid_x0": valid_box[0], "sat_valid_y0": valid_box[1],
        "sat_valid_x1": valid_box[2], "sat_valid_y1": valid_box[3], "sat_real_fraction": real,
        "src_cam_x": cam_src[0], "src_cam_y": cam_src[1], "src_gsd": src_gsd,
    }
    if "rands" in sample.extra:
        row.update(shift_x_px=shift[0], shift_y_px=shift[1])
    if "camera_height_m" in sample.extra:  # DReSS-D names carry the camera height
        row["camera_height_m"] = sample.extra["camera_height_m"]
    if not with_images:
        return row, []
    codec = sat_cfg["codec"]
    if neighbours:
        others = [(source_images.decode(read_bytes(path), path, src_sat_hw), dx, dy) for path, dx, dy in neighbours]
        sat = mosaic_crop(tile, crop, others, plan)
    else:
        sat = warp_crop(tile, crop)
    return row, [
        ("pano.jpg", encode_member("pano.jpg", pano, pano_cfg)),
        (f"sat.{codec}", encode_member(f"sat.{codec}", sat, sat_cfg)),
    ]


def crop_gsd(sat_cfg: dict, src_gsd: float, tile_hw: tuple[int, int]) -> float:
    """Metres per crop pixel: ``sat.gsd`` for every crop (``sat.fit: gsd``), or FG2's whole tile
    resized to ``sat.size`` (``sat.fit: tile``: the tile's own GSD times its width over the size)."""
    if sat_cfg["fit"] == "tile":
        return src_gsd * tile_hw[1] / sat_cfg["size"]
    return float(sat_cfg["gsd"])


def split_shift(sample: Sample, sat_cfg: dict) -> tuple[float, float]:
    """Tile pixels by which the satellite content moves before the crop (Slice-Loc's protocol).

    DReSS-D split lines carry ``o_rand x_rand y_rand`` in [-1, 1]; Slice-Loc shifts the tile by
    ``(x_rand, y_rand) * 160`` px, so the camera lands that far east / south of the crop centre.
    The values are frozen in the split file: every run and every user sees the same offsets.
    """
    rands, range_px = sample.extra.get("rands"), float(sat_cfg.get("split_shift_px", 0))
    if not rands or not range_px:
        return 0.0, 0.0
    return rands[1] * range_px, rands[2] * range_px


def read_corner_box(path: str) -> tuple[float, float, float, float]:
    """(tl_lon, tl_lat, br_lon, br_lat) from a DReSS-D tl_pos.txt; BadInput unless a valid box."""
    text = read_bytes(path).decode("utf-8", errors="replace")
    try:
        (tl_lon, tl_lat), (br_lon, br_lat) = [tuple(float(v) for v in line.split())
                                              for line in text.strip().splitlines()]
    except ValueError:
        raise BadInput("bad_geo", f"{path}: expected 'tl_lon tl_lat' and 'br_lon br_lat' on two lines, "
                                  f"got {text[:60]!r}") from None
    if not (-180 <= tl_lon < br_lon <= 180 and 90 >= tl_lat > br_lat >= -90):
        raise BadInput("bad_geo", f"{path}: corners ({tl_lon}, {tl_lat}) / ({br_lon}, {br_lat}) are not a "
                                  "north-up box (top-left west and north of bottom-right)")
    return tl_lon, tl_lat, br_lon, br_lat


def satellite_geometry(sample: Sample, tile_hw: tuple[int, int]) -> tuple[tuple[float, float], float]:
    """Camera pixel and GSD of the source satellite image: from the labels, or a corner box. A
    camera that does not fall inside its tile is BadInput (``camera_outside_tile``): the label or
    the name lies, and the crop would show another place."""
    if "tl_pos" not in sample.extra:
        cam, gsd = (sample.cam_x_src, sample.cam_y_src), sample.src_gsd
        where = sample.source
    else:
        cam, gsd = _box_geometry(sample, tile_hw)
        where = sample.pano_path
    h, w = tile_hw
    if not (0 <= cam[0] < w and 0 <= cam[1] < h):  # False for NaN too
        metres = math.hypot(cam[0] - w / 2, cam[1] - h / 2) * gsd
        raise BadInput("camera_outside_tile", f"{where}: the camera is at pixel ({cam[0]:.1f}, {cam[1]:.1f}) of "
                                              f"{sample.sat_path}, outside its {w} x {h} pixels ({metres:.0f} m from "
                                              "its centre)")
    return cam, gsd


def _box_geometry(sample: Sample, tile_hw: tuple[int, int]) -> tuple[tuple[float, float], float]:
    """DReSS-D: the camera pixel from the name's coordinates in the tile's corner box, and its GSD."""
    box = read_corner_box(sample.extra["tl_pos"])
    gx, gy = geometry.box_gsd(*box, tile_hw[1], tile_hw[0])
    if abs(gx - gy) > 0.02 * gx:
        raise BadInput("bad_geo", f"{sample.extra['tl_pos']}: pixels are {gx:.4f} m wide but {gy:.4f} m "
                                  "tall; expected a square-pixel north-up tile")
    cam = geometry.lonlat_to_box_pixel(sample.lon, sample.lat, *box, tile_hw[1], tile_hw[0])
    return (float(cam[0]), float(cam[1])), (gx + gy) / 2


def quarantine_from(sample: Sample, err: BadInput) -> QuarantineRow:
    return QuarantineRow(sample.key, err.detail.split(": ", 1)[0], err.reason, err.detail)


def build_cvfm_members(sample: Sample, config: dict) -> tuple[dict, list[tuple[str, bytes]]]:
    """The images of a pair plus its correspondence field and quality statistics."""
    row, members = build_members(sample, config, bool(config["store_images"]))
    spec = PRESETS[config["depth_format"]]
    depth = decode_depth(read_bytes(sample.extra["depth"]), sample.extra["depth"], spec,
                         tuple(config["source_sizes"]["depth"]))
    sx, sy, dist, valid = cvfm.correspondence_field(
        depth, (row["pano_width"], row["pano_height"]), (row["cam_x"], row["cam_y"]), row["gsd"],
        row["sat_size"], float(config["max_distance_m"]), row["yaw"], config["valid_distance"])
    stats = cvfm.field_stats(dist, valid)
    if stats["valid_fraction"] < float(config["min_valid_fraction"]):
        raise BadInput("low_valid_area", f"{sample.extra['depth']}: {stats['valid_fraction']:.2%} of the "
                                         f"depth pixels are valid within {config['max_distance_m']} m "
                                         f"(min_valid_fraction {config['min_valid_fraction']})")
    row.update(stats, depth_height=depth.shape[0], depth_width=depth.shape[1],
               max_distance_m=float(config["max_distance_m"]), valid_distance=config["valid_distance"])
    return row, [*members, ("cvfm.npz", encode_member("cvfm.npz", cvfm.field_arrays(sx, sy, valid)))]


def builder_for(dataset: str):
    """The sample builder of ``dataset``: a sample's index row and tar members from its inputs (CVFM pairs
    add the correspondence field)."""
    return build_cvfm_members if dataset_kind(dataset).correspondence else build_members
