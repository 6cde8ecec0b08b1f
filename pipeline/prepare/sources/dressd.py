"""The DReSS-D layout (Slice-Loc; docs/source-formats.md): split files -> samples.

```
<root>/<City>/panorama/<City>,<panoid>,<lat>,<lon>,<hei>,<year>.jpg
<root>/<City>/depth/North/<same stem>.depthmap.jpg
<root>/<City>/sat_img/<panoid>/satellite.jpg   and   tl_pos.txt ("tl_lon tl_lat\\nbr_lon br_lat")
<root>/split_slice_loc/<City>/{same_area_balanced_train,same_area_balanced_test,pano_label_balanced}.txt
```
Split lines read ``<pano file> <o_rand> <x_rand> <y_rand>``. The satellite geometry (GSD from the
corner box, camera pixel) is read by the shard task from ``tl_pos.txt``, not here.
"""

from __future__ import annotations

import fsspec

from pipeline.prepare.sources import common
from pipeline.settings.config_schema import ConfigError
from pipeline.storage.records import Sample

CITIES = ("Sydney", "Chicago", "Johannesburg", "Tokyo", "Rio", "London")
CROSS_AREA_TRAIN = ("Tokyo", "Rio", "London")
CROSS_AREA_TEST = ("Chicago", "Johannesburg", "Sydney")
SPLIT_DIR = "split_slice_loc"
SPLIT_FILES = {"train": "same_area_balanced_train", "test": "same_area_balanced_test",
               "all": "pano_label_balanced"}


def depth_name(pano_name: str) -> str:
    return pano_name[: -len(".jpg")] + ".depthmap.jpg"


def _parse(line: str, city: str):
    fields = line.split()
    if len(fields) != 4:
        raise ValueError(f"expected 4 whitespace-separated fields, found {len(fields)}")
    rands = common.finite_values(fields[1:], "split value (o_rand x_rand y_rand)", 1.0)
    parts = fields[0][: -len(".jpg")].split(",") if fields[0].endswith(".jpg") else []
    if len(parts) != 6 or parts[0] != city:
        raise ValueError(f"panorama name {fields[0]!r} is not '{city},<panoid>,<lat>,<lon>,<hei>,<year>.jpg'")
    common.check_lat_lon(parts[2], parts[3])
    common.finite_values([parts[4]], "camera height")
    return fields[0], parts, rands


def _parse_entry(line: str, city: str) -> tuple[str, str, dict]:
    pano, parts, rands = _parse(line, city)
    return pano, parts[1], {"parts": parts, "rands": rands, "shift": tuple(rands[1:])}  # x_rand, y_rand


def read_dressd(root: str, val_fraction: float = 0.2, split_seed: int = 0,
                accept: set[str] | None = None) -> common.SourceIndex:
    """Build the source index of a DReSS-D root (full or partial).

    ``accept`` keeps only the listed keys (``<City>_<panoid>``) or panorama file names; the rest
    are not inputs at all (the paper's manually checked CVFM pairs are such a list).
    """
    fs, base = fsspec.core.url_to_fs(root)
    if not fs.isdir(common.join(base, SPLIT_DIR)):
        raise common.LayoutError(f"{root}: no DReSS-D split folder. Expected {SPLIT_DIR}/<City>/ holding "
                          f"{', '.join(v + '.txt' for v in SPLIT_FILES.values())}, and <City>/panorama/, "
                          "<City>/depth/North/, <City>/sat_img/<panoid>/ beside it"
                          f"{common.parent_hint(str(root), CITIES, (SPLIT_DIR,))}")
    samples, quarantine, accepted = [], [], set()
    scan = common.LabelScan(root, CROSS_AREA_TRAIN, CROSS_AREA_TEST)

    def open_city(city: str) -> common.CityFiles | None:
        split_folder = common.join(base, SPLIT_DIR, city)
        if not fs.isdir(split_folder) or not fs.isdir(common.join(base, city, "panorama")):
            return None
        label_files, lacking = [], []
        for role, name in SPLIT_FILES.items():
            path = common.join(split_folder, f"{name}.txt")
            if not fs.isfile(path):
                lacking.append(path)
                continue
            text = common.read_label_text(fs, path)
            label_files.append((role, path, text.splitlines(), text))
        return common.CityFiles(label_files, lacking, (common.file_names(fs, common.join(base, city, "panorama")),
                                                       common.file_names(fs, common.join(base, city, "sat_img"))))

    none_found = (f"{root}: none of the DReSS-D cities {', '.join(CITIES)} has a split folder under {SPLIT_DIR}/ "
                  "and images under <root>/<City>/panorama/")
    for city, entries, (panos, sat_dirs) in common.read_cities(scan, CITIES, open_city, _parse_entry, quarantine,
                                                               none_found, accept=accept, accepted=accepted,
                                                               must_agree=("shift",)):
        for panoid, e in entries.items():
            key = f"{city}_{panoid}"
            sat_dir = common.join(base, city, "sat_img", panoid)
            if e["pano"] not in panos:
                pano_path = common.join(base, city, "panorama", e["pano"])
                quarantine.append(common.missing_file(key, e["source"], pano_path, "panorama listed in the split"))
                continue
            if panoid not in sat_dirs:
                quarantine.append(common.missing_file(key, e["source"], f"{sat_dir}/satellite.jpg", "satellite folder"))
                continue
            roles = common.protocol_roles(key, city, e.get("same_area", ""), bool(e.get("cross_area")),
                                   CROSS_AREA_TRAIN, split_seed, val_fraction)
            samples.append(Sample(
                key=key, city=city, pano_path=common.join(base, city, "panorama", e["pano"]),
                sat_path=f"{sat_dir}/satellite.jpg", pano_name=e["pano"], sat_name=f"sat_img/{panoid}",
                lat=float(e["parts"][2]), lon=float(e["parts"][3]), cam_x_src=float("nan"),
                cam_y_src=float("nan"), src_gsd=float("nan"), yaw=0.0, roles=roles, source=e["source"],
                extra={"tl_pos": f"{sat_dir}/tl_pos.txt",
                       "depth": common.join(base, city, "depth", "North", depth_name(e["pano"])),
                       "rands": e["rands"], "camera_height_m": float(e["parts"][4])}))
    info = scan.info(common.join(base, SPLIT_DIR))
    if accept is not None:
        info["accept_list_unmatched"] = sorted(accept - accepted)
    return common.SourceIndex(samples, quarantine, scan.inputs, info)


def read(root: str, config: dict, accept: set[str] | None = None) -> common.SourceIndex:
    """The registry's reader: :func:`read_dressd` with the config's split settings."""
    if config["sat"]["fill"] != "pad":
        raise ConfigError(f"sat.fill={config['sat']['fill']}: only VIGOR's tiles form a grid named by their "
                          "centres; DReSS-D's 1280-px tiles cover every crop (use sat.fill=pad)")
    return read_dressd(root, config["val_fraction"], config["split_seed"], accept)


SOURCE = common.Source("dressd", f"{SPLIT_DIR}/<City>/*.txt, <City>/panorama/, <City>/depth/North/, "
                "<City>/sat_img/<panoid>/{satellite.jpg,tl_pos.txt}", read)
