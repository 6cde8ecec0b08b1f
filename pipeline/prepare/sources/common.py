"""What every source shares: the source description and index, layout errors, protocol roles,
the seeded validation fold, label-file reading and key safety."""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pipeline.storage.records import QuarantineRow, Sample, in_validation_fold
from viewbridge.errors import UserError


class LayoutError(UserError):
    """The root does not hold the expected layout; the message says what is missing."""


@dataclass
class SourceIndex:
    """A source's reading of a root: the samples to write, the inputs already refused, counts, facts."""

    samples: list[Sample]
    quarantine: list[QuarantineRow]
    inputs: int
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Source:
    """A dataset layout: how to read a root (local path or fsspec URL) into a SourceIndex.

    ``read(root, config, accept)`` never decodes an image; it names every missing folder or file
    (LayoutError for the layout, ``missing_file`` quarantine rows for samples), so the dry run and
    the job see the same plan. ``accept``: keep only these keys, when the source supports lists.
    """

    name: str
    layout: str  # the on-disk layout in one line, for errors and --help
    read: Callable[[str, dict, set[str] | None], SourceIndex]


@dataclass
class LabelScan:
    """What a source found while reading a root: the cities present and missing, and every label
    file read with its digest. ``info`` is the index's ``info`` (written to the manifest's
    ``source``); its ``split_fingerprint`` lets a resume refuse labels that changed in between."""

    root: str
    cross_train: tuple[str, ...]
    cross_test: tuple[str, ...]
    inputs: int = 0  # inputs the label files count (collect_entries)
    present: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    label_files: dict[str, str] = field(default_factory=dict)
    missing_split_files: dict[str, list[str]] = field(default_factory=dict)  # city present -> files it lacks
    _fingerprint: Any = field(default_factory=hashlib.sha256, repr=False)

    def add_labels(self, role: str, path: str, lines: list[str], digested: str) -> tuple[str, str, list[str]]:
        """Record one label file; returns ``(role, path, lines)`` for :func:`collect_entries`.
        ``digested`` is the text its digest covers (each source keeps the text it has always hashed,
        so outputs written by earlier versions still resume)."""
        digest = hashlib.sha256(digested.encode())
        self._fingerprint.update(path.encode() + digest.digest())
        self.label_files[path] = digest.hexdigest()
        return role, path, lines

    def lacks(self, city: str, paths: list[str]) -> None:
        """A city that is present lacks these split files (a partial download: its panoramas would
        change role without them)."""
        if paths:
            self.missing_split_files[city] = paths

    def info(self, label_folder: str) -> dict:
        return {"root": self.root, "label_folder": label_folder, "cities": self.present,
                "missing_cities": self.missing, "missing_split_files": self.missing_split_files,
                "missing_splits": missing_protocol_splits(self.present, self.cross_train, self.cross_test),
                "split_fingerprint": self._fingerprint.hexdigest(), "label_files": self.label_files}


@dataclass
class CityFiles:
    """What a source found of one present city: its label files ``(role, path, lines, digested)`` in
    reading order (``digested``: the text the digest covers), the split files it lacks, and whatever the
    source listed of the city's image folders (handed back with the city's entries)."""

    label_files: list[tuple[str, str, list[str], str]]
    lacking: list[str]
    listing: Any = None


def read_cities(scan: LabelScan, cities: tuple[str, ...], open_city: Callable[[str], CityFiles | None],
                parse: Callable[[str, str], tuple[str, str, dict]], quarantine: list, none_found: str, **collect):
    """The per-city reading loop of every source: yields ``(city, entries, listing)`` per present city.

    ``open_city(city)``: None for an absent city, else its :class:`CityFiles`; ``parse(line, city)``:
    :func:`collect_entries`'s parser (``collect``: its other options). Label files are recorded in
    ``scan`` and their inputs counted in ``scan.inputs``. LayoutError(``none_found``) when no city is
    present."""
    for city in cities:
        files = open_city(city)
        if files is None:
            scan.missing.append(city)
            continue
        scan.present.append(city)
        scan.lacks(city, files.lacking)
        label_lines = [scan.add_labels(*label_file) for label_file in files.label_files]
        entries, counted = collect_entries(city, label_lines, lambda line, c=city: parse(line, c), quarantine,
                                           **collect)
        scan.inputs += counted
        yield city, entries, files.listing
    if not scan.present:
        raise LayoutError(none_found)


class LabelValueError(ValueError):
    """A label line that parses but holds a value no camera can have (NaN, infinity, a latitude
    beyond the poles, a split shift outside [-1, 1]): quarantined as ``bad_label_value``."""


def finite_values(texts, what: str, bound: float = math.inf) -> list[float]:
    """``texts`` as floats (ValueError if one is not a number), each finite with ``|v| <= bound``
    (LabelValueError otherwise)."""
    try:
        values = [float(t) for t in texts]
    except ValueError:
        raise ValueError(f"non-numeric {what} among {list(texts)}") from None
    bad = [t for t, v in zip(texts, values, strict=True) if not (math.isfinite(v) and abs(v) <= bound)]
    if bad:
        limit = "finite" if bound == math.inf else f"finite and within +-{bound:g}"
        raise LabelValueError(f"{what} {', '.join(map(repr, bad))}: expected {limit} numbers")
    return values


def check_lat_lon(lat: str, lon: str) -> None:
    finite_values([lat], "latitude", 90.0)
    finite_values([lon], "longitude", 180.0)


def parent_hint(base: str, cities: tuple[str, ...], label_folders: tuple[str, ...]) -> str:
    """``; ... the dataset root is <parent>`` when ``base`` is a city folder or the label folder, or a
    folder up to two levels inside one (the outermost such folder decides)."""
    parts = base.rstrip("/").split("/")
    depths = [d for d in (3, 2, 1) if len(parts) > d and parts[-d] in (*cities, *label_folders)]
    if not depths:
        return ""
    depth = depths[0]
    name = parts[-depth]
    what = "the label folder" if name in label_folders else f"the city folder {name!r}"
    root = "/".join(parts[:-depth]) or "/"
    return f"; {base} is {what if depth == 1 else 'inside ' + what}: the dataset root is {root}"


def join(base: str, *parts: str) -> str:
    """An fsspec path below ``base``."""
    return "/".join([base.rstrip("/"), *parts])


def missing_file(key: str, source: str, path: str, what: str) -> QuarantineRow:
    """The quarantine row of a sample whose ``path`` (a ``what``, e.g. "panorama listed in the labels")
    is not in the root."""
    return QuarantineRow(key, source, "missing_file", f"{path}: {what} is missing")


def protocol_roles(key: str, city: str, same_area: str, in_cross_area: bool,
                   cross_train_cities: tuple[str, ...], seed: int, val_fraction: float) -> dict:
    """{protocol: role} for one panorama.

    ``same_area`` is 'train', 'test' or '' (not listed); training panoramas of each protocol fall
    into its validation fold by a seeded hash of the key.
    """
    roles = {"same_area": same_area, "cross_area": ""}
    if same_area == "train" and in_validation_fold("same_area", seed, key, val_fraction):
        roles["same_area"] = "val"
    if in_cross_area:
        if city in cross_train_cities:
            val = in_validation_fold("cross_area", seed, key, val_fraction)
            roles["cross_area"] = "val" if val else "train"
        else:
            roles["cross_area"] = "test"
    return roles


class PartialDownloadError(UserError):
    pass


def missing_split_lines(info: dict) -> list[str]:
    """One line per present city that lacks split files: ``<City>: <file>, <file>``."""
    return [f"{city}: {', '.join(paths)}" for city, paths in (info.get("missing_split_files") or {}).items()]


def check_complete(info: dict, allow_partial: bool) -> None:
    """Refuse a root where a present city lacks split files, unless ``allow_partial``: each such
    panorama would silently move to another split (or out of one)."""
    if (lines := missing_split_lines(info)) and not allow_partial:
        files = "; ".join(lines)
        raise PartialDownloadError(f"{info.get('root')}: partial download, split files missing ({files}); "
                                   "their panoramas would change split. Download them, or pass --allow-partial")


def missing_protocol_splits(present: list[str], cross_train: tuple[str, ...], cross_test: tuple[str, ...]) -> list:
    """Protocol splits that a partial download cannot fill (same-area ones exist with any city)."""
    missing = []
    if not set(cross_train) & set(present):
        missing += ["cross_area/train", "cross_area/val"]
    if not set(cross_test) & set(present):
        missing.append("cross_area/test")
    return missing


def file_names(fs, folder: str) -> set[str]:
    """Names of the entries of ``folder`` from one listing (empty when the folder is absent)."""
    if not fs.isdir(folder):
        return set()
    return {p.rsplit("/", 1)[-1] for p in fs.ls(folder, detail=False)}


MAX_LABEL_FILE_BYTES = 256 << 20  # VIGOR's largest split file is about 7 MB
MAX_LABEL_LINE = 4096  # characters; a real line is about 250 (VIGOR) or 90 (DReSS-D)


def read_label_text(fs, path: str) -> str:
    """A label file's text as real files come: UTF-8 with or without a byte-order mark (which would
    otherwise glue itself to the first name), CRLF or LF line ends; undecodable bytes are replaced
    so the line that holds them fails to parse and is quarantined with its file and line. At most
    ``MAX_LABEL_FILE_BYTES`` are read: a larger file (an endless device behind the name) is a
    LayoutError naming it."""
    with fs.open(path, "rb") as f:
        data = f.read(MAX_LABEL_FILE_BYTES + 1)
    if len(data) > MAX_LABEL_FILE_BYTES:
        raise LayoutError(f"{path}: larger than {MAX_LABEL_FILE_BYTES} bytes; not a label file")
    return data.decode("utf-8-sig", errors="replace")


SAFE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def refuse_unsafe_key(key: str, where: str, refused: set[str], quarantine: list) -> int | None:
    """None when ``key`` is safe for every reader; else quarantine it once (``unsafe_key``) and
    return how many new inputs that is (1 the first time, 0 when another split file lists it again).

    Webdataset splits a key at its first dot and '/' or blanks change paths; real VIGOR and
    DReSS-D panorama ids use letters, digits, '_' and '-' only."""
    if SAFE_KEY.fullmatch(key):
        return None
    if key in refused:
        return 0
    refused.add(key)
    quarantine.append(QuarantineRow(key, where, "unsafe_key", f"{where}: key {key!r} may hold only letters, "
                                                              "digits, '_' and '-' (webdataset splits keys at dots)"))
    return 1


def collect_entries(city: str, label_lines, parse, quarantine: list, accept: set[str] | None = None,
                    accepted: set[str] | None = None, must_agree: tuple[str, ...] = ()) -> tuple[dict, int]:
    """A city's panoramas from its label files, and how many inputs they count.

    ``label_lines``: ``(role, path, lines)`` in reading order, role ``train`` / ``test`` (same-area)
    or ``all`` (the cross-area list). ``parse(line)`` -> ``(pano file, panoid, payload dict)`` or
    ValueError. Bad lines, unsafe keys and a panorama listed twice become quarantine rows; with
    ``accept``, keys and panorama names outside it are not inputs (matches go into ``accepted``).
    A panorama whose files disagree on a ``must_agree`` payload field (DReSS-D's shifts) is quarantined
    as ``conflicting_labels`` naming both lines: which one is true cannot be told.
    Returns ``{panoid: {"pano", "source", "same_area"?, "cross_area"?, **payload}}``.
    """
    entries: dict[str, dict] = {}
    refused: set[str] = set()
    conflicting: set[str] = set()
    inputs = 0
    for role, path, lines in label_lines:
        seen: set[str] = set()
        for lineno, line in enumerate(lines, 1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                if len(line) > MAX_LABEL_LINE:
                    raise ValueError(f"a line of {len(line)} characters (a label line has at most {MAX_LABEL_LINE})")
                pano, panoid, payload = parse(line)
            except ValueError as err:
                inputs += 1
                reason = "bad_label_value" if isinstance(err, LabelValueError) else "bad_label_line"
                quarantine.append(QuarantineRow(f"{city}:{line.split()[0][:64]}", where, reason, f"{where}: {err}"))
                continue
            key = f"{city}_{panoid}"
            if (counted := refuse_unsafe_key(key, where, refused, quarantine)) is not None:
                inputs += counted
                continue
            if accept is not None:
                if key not in accept and pano not in accept:
                    continue
                accepted.update({key, pano})
            if panoid in seen or (role != "all" and entries.get(panoid, {}).get("same_area")):
                inputs += 1
                quarantine.append(QuarantineRow(key, where, "duplicate_key",
                                                f"{where}: panorama {pano} is listed again"))
                continue
            seen.add(panoid)
            if panoid in conflicting:
                continue
            if panoid not in entries:
                inputs += 1
                entries[panoid] = {"pano": pano, "source": where, **payload}
            elif differing := [f for f in must_agree if entries[panoid][f] != payload[f]]:
                first = entries.pop(panoid)
                conflicting.add(panoid)
                quarantine.append(QuarantineRow(key, where, "conflicting_labels", (
                    f"{where}: {', '.join(differing)} {payload[differing[0]]} disagree with {first['source']}: "
                    f"{first[differing[0]]}")))
                continue
            if role == "all":
                entries[panoid]["cross_area"] = True
            else:
                entries[panoid]["same_area"] = role
    return entries, inputs
