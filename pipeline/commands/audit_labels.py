"""`pipeline audit-labels`: labels against the coordinates in the file names.

VIGOR: every delta (the positive and the three semi-positives of each line) is derived again from the
panorama's and the tile's lat/lon (Web Mercator, zoom 20, the 640-px tile: `geometry.mercator_delta`)
and compared with the split file. Only label files are read: a partial download (or labels alone)
is enough, from a local path or any fsspec URL.

DReSS-D: Slice-Loc takes the tile centre as the camera; we place it from the name's coordinates in the
tile's corner box (`tl_pos.txt`). Each pair's camera is compared with its tile's centre, so a name that
disagrees with its tile by more than a pixel is reported (the tile's size is read from its header).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.prepare.sources.vigor import CITIES, LABEL_FILES, open_root, parse_label_line, read_label_file
from pipeline.storage.atomic import write_image_atomic
from pipeline.storage.output_guard import claim_output
from viewbridge import geometry

KINDS = ("positive", "semi-positive")


@dataclass
class Audit:
    rows: list[dict]  # one per label line and tile
    malformed: list[str] = field(default_factory=list)  # "file:line: reason"
    folder: str = ""

    def summary(self) -> list[dict]:
        """Per city, split file and kind: count, median / p99 / max disagreement, count above 2 px."""
        groups: dict[tuple, list[dict]] = {}
        for r in self.rows:
            groups.setdefault((r["city"], r["split_file"], KINDS[min(r["tile_index"], 1)]), []).append(r)
        out = []
        for (city, split_file, kind), rows in sorted(groups.items()):
            px = np.array([r["diff_px"] for r in rows])
            metres = np.array([r["diff_m"] for r in rows])
            out.append({"city": city, "split_file": split_file, "kind": kind, "count": len(rows),
                        "median_px": float(np.median(px)), "p99_px": float(np.percentile(px, 99)),
                        "max_px": float(px.max()), "max_m": float(metres.max()),
                        "median_m": float(np.median(metres)), "above_2px": int((px > 2).sum()),
                        "above_1px": int((px > 1).sum())})
        return out


def _tile_latlon(name: str) -> tuple[float, float]:
    if not (name.startswith("satellite_") and name.endswith(".png")):
        raise ValueError(f"satellite name {name!r} is not 'satellite_<lat>_<lon>.png'")
    lat, lon = name[len("satellite_"):-len(".png")].split("_")
    return float(lat), float(lon)


def audit_labels(root: str, labels: str = "auto") -> Audit:
    """Derive every delta of every label file under ``root``'s label folder and compare."""
    fs, _, folder = open_root(root, labels)
    audit = Audit([], folder=folder)
    for city in CITIES:
        for name in LABEL_FILES.values():
            found = read_label_file(fs, f"{folder.rstrip('/')}/{city}", name)
            if found is None:
                continue
            path, lines = found
            split_file = path.rsplit("/", 1)[-1]
            for lineno, line in enumerate(lines, 1):
                if not line.strip():
                    continue
                try:
                    pano, sats = parse_label_line(line)
                    cam_lat, cam_lon = (float(v) for v in pano.split(",")[1:3])
                    tiles = [(sat, d_row, d_col, _tile_latlon(sat)) for sat, d_row, d_col in sats]
                except ValueError as err:
                    audit.malformed.append(f"{path}:{lineno}: {err}")
                    continue
                for k, (sat, d_row, d_col, (t_lat, t_lon)) in enumerate(tiles):
                    dr, dc = geometry.mercator_delta(cam_lat, cam_lon, t_lat, t_lon)
                    diff = float(np.hypot(d_row - dr, d_col - dc))
                    audit.rows.append({
                        "city": city, "split_file": split_file, "line": lineno,
                        "key": f"{city}_{pano.split(',')[0]}", "tile_index": k, "tile": sat,
                        "label_d_row": d_row, "label_d_col": d_col, "derived_d_row": dr, "derived_d_col": dc,
                        "diff_px": diff, "diff_m": diff * geometry.VIGOR_GSD[city]})
    return audit


DRESSD_CHECK = "camera vs tile centre"


def audit_dressd(root: str) -> Audit:
    """Every DReSS-D pair's camera, placed from the name's coordinates in its tile's corner box,
    against the tile's centre (Slice-Loc's camera); an unreadable box or tile is a malformed entry."""
    from pipeline.prepare.sample_builder import read_bytes, read_corner_box
    from pipeline.prepare.sources.dressd import SPLIT_DIR, read_dressd
    from pipeline.storage.members import MemberError, image_shape
    from pipeline.storage.records import BadInput

    index = read_dressd(root)
    audit = Audit([], folder=f"{root.rstrip('/')}/{SPLIT_DIR}")
    for sample in sorted(index.samples, key=lambda s: s.key):
        try:
            box = read_corner_box(sample.extra["tl_pos"])
            h, w, _ = image_shape("jpg", read_bytes(sample.sat_path))
        except (BadInput, MemberError) as err:
            audit.malformed.append(f"{sample.extra['tl_pos']}: {err}")
            continue
        x, y = geometry.lonlat_to_box_pixel(sample.lon, sample.lat, *box, w, h)
        gsd = float(np.mean(geometry.box_gsd(*box, w, h)))
        diff = float(np.hypot(float(x) - w / 2, float(y) - h / 2))
        audit.rows.append({"city": sample.city, "split_file": DRESSD_CHECK, "line": 0, "key": sample.key,
                           "tile_index": 0, "tile": sample.sat_path, "cam_x": float(x), "cam_y": float(y),
                           "centre_x": w / 2, "centre_y": h / 2, "diff_px": diff, "diff_m": diff * gsd})
    return audit


AUDITS = {"vigor": audit_labels, "dressd": lambda root, _labels: audit_dressd(root)}  # layout -> (root, labels)


def audit_layout(layout: str, root: str, labels: str = "auto") -> Audit:
    """The audit of a root in ``layout`` (``pipeline.settings.datasets.LAYOUTS``); ``labels``: VIGOR's labels."""
    if layout not in AUDITS:
        raise ValueError(f"no label audit for the {layout!r} layout (known: {', '.join(AUDITS)})")
    return AUDITS[layout](root, labels)


def format_table(audit: Audit) -> str:
    lines = [f"labels: {audit.folder}",
             f"{'city':<13} {'split file':<44} {'kind':<13} {'count':>6} | {'median':>7} {'p99':>7} {'max px':>7} "
             f"{'max m':>6} | {'> 1 px':>6} {'> 2 px':>6}"]
    for s in audit.summary():
        lines.append(f"{s['city']:<13} {s['split_file']:<44} {s['kind']:<13} {s['count']:>6} | {s['median_px']:7.2f} "
                     f"{s['p99_px']:7.2f} {s['max_px']:7.2f} {s['max_m']:6.2f} | {s['above_1px']:>6} "
                     f"{s['above_2px']:>6}")
    lines.append(f"malformed lines: {len(audit.malformed)}")
    lines.extend(f"  {m}" for m in audit.malformed[:20])
    return "\n".join(lines)


def histogram_png(rows: list[dict], path: Path, title: str, width: int = 720, height: int = 300) -> None:
    """Counts of the disagreement (px, log scale), positives in green and semi-positives in orange."""
    import cv2

    canvas = np.full((height, width, 3), 255, np.uint8)
    margin, bins = 50, 40
    top = max(4.0, max((r["diff_px"] for r in rows), default=0.0))
    edges = np.linspace(0, top, bins + 1)
    counts = [np.histogram([r["diff_px"] for r in rows if min(r["tile_index"], 1) == k], edges)[0] for k in (0, 1)]
    peak = np.log1p(max(int(c.max()) for c in counts) or 1)
    bar = (width - 2 * margin) / bins
    for k, (c, colour) in enumerate(zip(counts, ((0, 160, 0), (0, 140, 255)), strict=True)):
        for i, n in enumerate(c):
            if n:
                h = np.log1p(n) / peak * (height - 2 * margin)
                x0 = int(margin + i * bar + k * bar / 2)
                cv2.rectangle(canvas, (x0, int(height - margin - h)), (int(x0 + bar / 2) - 1, height - margin),
                              colour, -1)
    x2 = int(margin + 2 / top * (width - 2 * margin))
    cv2.line(canvas, (x2, margin), (x2, height - margin), (0, 0, 200), 1)
    cv2.putText(canvas, f"{title}: |label - derived| px, log count; green positives, orange semi-positives; "
                        f"red line 2 px", (margin, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "0", (margin, height - 30), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"{top:.1f}", (width - margin - 30, height - 30), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (80, 80, 80), 1, cv2.LINE_AA)
    write_image_atomic(path, canvas)


def write_outputs(audit: Audit, out: Path) -> list[Path]:
    """``audit.parquet``, ``summary.csv`` and one histogram per city; returns the files written."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    claim_output(out, "audit-labels")
    pq.write_table(pa.Table.from_pylist(audit.rows) if audit.rows else pa.table({"key": pa.array([], pa.string())}),
                   out / "audit.parquet")
    summary = audit.summary()
    with open(out / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(summary[0]) if summary else ["city"])
        writer.writeheader()
        writer.writerows(summary)
    written = [out / "audit.parquet", out / "summary.csv"]
    for city in sorted({r["city"] for r in audit.rows}):
        png = out / f"{city}_histogram.png"
        histogram_png([r for r in audit.rows if r["city"] == city], png, city)
        written.append(png)
    return written
