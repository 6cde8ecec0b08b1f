"""The VIGOR layout (docs/source-formats.md): label files -> samples, bad lines -> quarantine rows.

Reads a local path or any fsspec URL. Label folders: ``splits__corrected/`` (preferred, with or
without the ``__corrected`` suffix) or the original ``splits/``; or a folder the user names.
"""

from __future__ import annotations

import fsspec

from pipeline.prepare.sources.common import (
    CityFiles,
    LabelScan,
    LayoutError,
    Source,
    SourceIndex,
    check_lat_lon,
    file_names,
    finite_values,
    join,
    missing_file,
    parent_hint,
    protocol_roles,
    read_cities,
    read_label_text,
)
from pipeline.prepare.sources.vigor_tiles import TileGrid
from pipeline.storage.records import QuarantineRow, Sample
from viewbridge import geometry

CITIES = ("NewYork", "Seattle", "SanFrancisco", "Chicago")
CROSS_AREA_TRAIN = ("NewYork", "Seattle")
CROSS_AREA_TEST = ("SanFrancisco", "Chicago")
LABEL_FILES = {"train": "same_area_balanced_train", "test": "same_area_balanced_test",
               "all": "pano_label_balanced"}
LABEL_FOLDERS = {"corrected": "splits__corrected", "original": "splits"}


def open_root(root: str, labels: str) -> tuple:
    """(filesystem, root path, label folder) of a VIGOR root; a LayoutError names what is missing."""
    fs, base = fsspec.core.url_to_fs(root)
    if not fs.isdir(base):
        raise LayoutError(f"{root}: dataset root not found")
    return fs, base, label_folder(fs, base, labels)


def label_folder(fs, base: str, labels: str) -> str:
    if labels in LABEL_FOLDERS:
        folder = join(base, LABEL_FOLDERS[labels])
        if not fs.isdir(folder):
            raise LayoutError(f"{folder}: label folder not found (labels={labels!r})")
        return folder
    if labels == "auto":
        for name in ("splits__corrected", "splits"):
            if fs.isdir(join(base, name)):
                return join(base, name)
        raise LayoutError(
            f"{base}: no VIGOR label folder. Expected splits__corrected/<City>/ or splits/<City>/ "
            f"holding {', '.join(v + '.txt' for v in LABEL_FILES.values())}, and <City>/panorama/, "
            f"<City>/satellite/ beside them{parent_hint(base, CITIES, tuple(LABEL_FOLDERS.values()))}")
    folder = labels if "://" in labels or labels.startswith("/") else join(base, labels)
    if not fs.isdir(folder):
        raise LayoutError(f"{folder}: label folder not found")
    return folder


def read_label_file(fs, folder: str, name: str) -> tuple[str, list[str]] | None:
    """(path, lines) of ``name__corrected.txt`` or ``name.txt``; None if neither exists."""
    for candidate in (f"{name}__corrected.txt", f"{name}.txt"):
        path = join(folder, candidate)
        if fs.isfile(path):
            return path, read_label_text(fs, path).splitlines()
    return None


def parse_label_line(line: str):
    """(pano_name, [(sat_name, d_row, d_col)] * 4) or raise ValueError with a reason."""
    fields = line.split()
    if len(fields) != 13:
        raise ValueError(f"expected 13 whitespace-separated fields, found {len(fields)}")
    sats = []
    for k in range(4):
        name, d_row, d_col = fields[1 + 3 * k: 4 + 3 * k]
        sats.append((name, *finite_values([d_row, d_col], "delta")))
    pano = fields[0]
    parts = pano.split(",")
    if len(parts) != 4 or not pano.endswith(",.jpg"):
        raise ValueError(f"panorama name {pano!r} is not '<panoid>,<lat>,<lon>,.jpg'")
    check_lat_lon(parts[1], parts[2])
    return pano, sats


def _parse_entry(line: str, city: str) -> tuple[str, str, dict]:
    """:func:`read_cities`'s parser (VIGOR's names do not hold the city)."""
    pano, sat_list = parse_label_line(line)
    return pano, pano.split(",")[0], {"sats": sat_list}


def read_vigor(root: str, labels: str = "auto", semi_positives: bool = False,
               val_fraction: float = 0.2, split_seed: int = 0, mosaic_extent_m: float | None = None) -> SourceIndex:
    """Build the source index of a VIGOR root (full or partial download). With ``mosaic_extent_m``
    (the crop's side in metres) each sample lists the city's tiles its crop reaches into."""
    fs, base, folder = open_root(root, labels)
    samples: list[Sample] = []
    quarantine: list[QuarantineRow] = []
    inputs = 0
    scan = LabelScan(root, CROSS_AREA_TRAIN, CROSS_AREA_TEST)

    def open_city(city: str) -> CityFiles | None:
        city_folder = join(folder, city)
        files = {role: read_label_file(fs, city_folder, name) for role, name in LABEL_FILES.items()}
        if not any(files.values()) or not fs.isdir(join(base, city, "panorama")):
            return None
        sats = file_names(fs, join(base, city, "satellite"))
        return CityFiles([(role, *files[role], "\n".join(files[role][1])) for role in ("train", "test", "all")
                          if files[role] is not None],
                         [join(city_folder, f"{LABEL_FILES[role]}.txt") for role, f in files.items() if f is None],
                         (file_names(fs, join(base, city, "panorama")), sats,
                          TileGrid(sats) if mosaic_extent_m else None))

    none_found = (f"{root}: none of the VIGOR cities {', '.join(CITIES)} has labels under {folder} and images "
                  "under <root>/<City>/panorama/")
    for city, entries, (panos, sats, grid) in read_cities(scan, CITIES, open_city, _parse_entry, quarantine,
                                                         none_found):
        for panoid, entry in entries.items():
            key = f"{city}_{panoid}"
            roles = protocol_roles(key, city, entry.get("same_area", ""), bool(entry.get("cross_area")),
                                   CROSS_AREA_TRAIN, split_seed, val_fraction)
            pano = entry["pano"]
            _, lat, lon, _ = pano.split(",")
            for k, (sat, d_row, d_col) in enumerate(entry["sats"][: 4 if semi_positives else 1]):
                skey = key if k == 0 else f"{key}_sp{k}"
                if pano not in panos:
                    quarantine.append(missing_file(skey, entry["source"], join(base, city, "panorama", pano),
                                                   "panorama listed in the labels"))
                    continue
                if sat not in sats:
                    quarantine.append(missing_file(skey, entry["source"], join(base, city, "satellite", sat),
                                                   "satellite image listed in the labels"))
                    continue
                cam_x, cam_y = geometry.vigor_delta_to_camera_px(d_row, d_col)
                extra = {} if grid is None else {"neighbours": [
                    (join(base, city, "satellite", name), dx, dy)
                    for name, dx, dy in grid.neighbours(sat, mosaic_extent_m / 2 / geometry.VIGOR_GSD[city])]}
                samples.append(Sample(
                    key=skey, city=city, pano_path=join(base, city, "panorama", pano),
                    sat_path=join(base, city, "satellite", sat), pano_name=pano, sat_name=sat,
                    lat=float(lat), lon=float(lon), cam_x_src=float(cam_x), cam_y_src=float(cam_y),
                    src_gsd=geometry.VIGOR_GSD[city], yaw=0.0, roles=roles, source=entry["source"],
                    sat_index=k, extra=extra))
            inputs += (min(len(entry["sats"]), 4) - 1) if semi_positives else 0
    return SourceIndex(samples, quarantine, scan.inputs + inputs, scan.info(folder))


def read(root: str, config: dict, accept: set[str] | None = None) -> SourceIndex:
    """The registry's reader: :func:`read_vigor` with the config's label and split settings."""
    if accept:
        raise LayoutError("VIGOR has no accept list: every labelled panorama is an input")
    sat = config["sat"]
    mosaic = sat["size"] * sat["gsd"] if sat["fill"] == "mosaic" else None
    return read_vigor(root, config["labels"], config["semi_positives"], config["val_fraction"], config["split_seed"],
                      mosaic)


SOURCE = Source("vigor", "splits__corrected/<City>/{same_area_balanced_train,same_area_balanced_test,"
                "pano_label_balanced}.txt (or splits/), <City>/panorama/, <City>/satellite/", read)
