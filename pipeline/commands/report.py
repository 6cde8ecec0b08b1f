"""`pipeline report`: one self-contained HTML page that shows a prepared dataset at a glance.

The page reads the manifest and the index (never every shard): counts that reconcile, quarantine
by reason with examples, the geometry of the crops, the stages, and a grid of sampled thumbnails
(their shards only). Plots are inline SVG with axes and counts, thumbnails small JPEGs beside the
page; it has no script and no external URL.
"""

from __future__ import annotations

import csv
import html
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from pipeline.model_stages import model_stage, stage_names
from pipeline.pictures.sample_drawing import draw_cvfm, draw_panorama, draw_satellite
from pipeline.pictures.svg_plots import svg_histogram
from pipeline.prepare.sources.common import missing_split_lines
from pipeline.settings.datasets import dataset_kind
from pipeline.stages.cvfm import decode_field
from pipeline.storage.atomic import write_image_atomic
from pipeline.storage.dataset import Dataset, open_dataset, read_sample, stored_images
from pipeline.storage.output_guard import claim_output
from pipeline.storage.provenance import code_version

BEV_EXTENT_M = 71.0  # the BEV grid the model sees about the crop centre (FG2's 41 x 41 cells)
# Every string from a dataset is escaped; the policy forbids scripts, frames, forms and anything
# fetched from elsewhere, in case a string ever slips through: the page shows its own pictures only.
CSP = ('<meta http-equiv="Content-Security-Policy" content="default-src \'none\'; img-src \'self\' file:; '
       'style-src \'unsafe-inline\'; base-uri \'none\'; form-action \'none\'">')
STYLE = """body{font-family:sans-serif;margin:24px;color:#222;max-width:1400px}
table{border-collapse:collapse;margin:8px 0 18px}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}.ok{color:#070}.bad{color:#b00}
.grid{display:flex;flex-wrap:wrap;gap:10px}.grid figure{margin:0;width:420px}.grid img{width:100%}
figcaption{font-size:12px;color:#555}h2{border-bottom:2px solid #ddd;padding-bottom:4px}"""


def _table(header: list[str], rows: list[list], left: int = 1, check: str | None = None) -> str:
    head = "".join(f'<th class="{"l" if i < left else ""}">{html.escape(str(h))}</th>' for i, h in enumerate(header))
    body = []
    for row in rows:
        cells = []
        for i, v in enumerate(row):
            attr = f' data-check="{check}-{html.escape(str(row[0]))}-{html.escape(str(header[i]))}"' if check else ""
            cells.append(f'<td class="{"l" if i < left else ""}"{attr}>{html.escape(str(v))}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _jpeg(path: Path, image: np.ndarray, width: int = 640) -> str:
    """A thumbnail as a small JPEG (at most ``width`` px wide); returns its name beside the page."""
    if image.shape[1] > width:
        image = cv2.resize(image, (width, round(image.shape[0] * width / image.shape[1])), interpolation=cv2.INTER_AREA)
    write_image_atomic(path, image, (cv2.IMWRITE_JPEG_QUALITY, 85))
    return path.name


def _figure(svg: str, caption: str) -> str:
    return f"<figure>{svg}<figcaption>{html.escape(caption)}</figcaption></figure>"


def _settings(manifest: dict) -> str:
    """What made the dataset, as a researcher states it in a paper: sizes, labels, splits, shards."""
    c, source = manifest["config"], manifest["source"]
    pano, sat = c.get("pano", {}), c.get("sat", {})
    rows = [["stored panorama", f"{pano.get('height')} x {pano.get('width')} px, JPEG q{pano.get('jpeg_quality')}"],
            ["stored satellite crop", f"{sat.get('size')} px at {sat.get('gsd')} m/px "
             f"({sat.get('size', 0) * sat.get('gsd', 0):.1f} m), {sat.get('codec')}, fit {sat.get('fit', 'gsd')}, "
             f"fill {sat.get('fill', 'pad')}"],
            ["labels", f"{label_folder(source)} (fingerprint {str(source.get('split_fingerprint'))[:12]})"],
            ["semi-positives", str(c.get("semi_positives", "-"))],
            ["validation", f"{c.get('val_fraction')} of each protocol's training panoramas, "
                           f"seed {c.get('split_seed')}"],
            ["shards", f"at most {c.get('shard_size')} samples and about {c.get('shard_bytes', 0) / 2**20:.0f} MiB per "
                       "tar part"],
            ["max error rate", str(c.get("max_error_rate"))]]
    if "split_shift_px" in sat:
        rows.append(["split shift", f"{sat['split_shift_px']} tile px (Slice-Loc)"])
    return "<h2>Settings</h2>" + _table(["setting", "value"], rows, left=2, check="setting")


def label_folder(source: dict) -> str:
    """The label folder as the user named the root: ``<root>/splits__corrected`` when it lies inside it."""
    folder, root = str(source.get("label_folder")), str(source.get("root"))
    name = folder.rstrip("/").rsplit("/", 1)[-1]
    return f"{root.rstrip('/')}/{name}" if folder.rstrip("/").endswith(f"{Path(root).name}/{name}") else folder


def _audit_plots(audit_dir: Path) -> str:
    """Per city: the label audit's disagreements in pixels (audit.parquet), 2 px marked."""
    import pyarrow.parquet as pq

    path = audit_dir / "audit.parquet"
    rows = pq.read_table(path).to_pylist() if path.is_file() else []
    figures = []
    for city in sorted({r["city"] for r in rows if "diff_px" in r}):
        diffs = [r["diff_px"] for r in rows if r["city"] == city]
        figures.append(_figure(svg_histogram(diffs, 0, max(4.0, float(np.percentile(diffs, 99))), "label vs derived "
                                             "camera pixel (px)", city, marks=((2.0, "2 px"),), check=f"audit-{city}"),
                               f"{city}: label deltas against the deltas derived from the coordinates"))
    return f'<div class="grid">{"".join(figures)}</div>' if figures else ""


def _thumbnail(dataset: Dataset, row: dict) -> np.ndarray:
    """Panorama with north, crop with camera and heading, the height map; CVFM: the overlay."""
    sample = read_sample(dataset, row["key"], row["shard"])
    meta = sample["json"]
    pano, sat = stored_images(sample, dataset)
    if dataset.description.correspondence:
        return draw_cvfm(pano, sat, *decode_field(sample["cvfm.npz"]))
    top = draw_panorama(pano, meta["yaw"])
    panels = [draw_satellite(sat, meta)]
    if "height.npy" in sample:
        h = sample["height.npy"].astype(np.float32)
        norm = np.clip((h - h.min()) / max(float(h.max() - h.min()), 1e-6) * 255, 0, 255).astype(np.uint8)
        panels.append(cv2.applyColorMap(cv2.resize(norm, sat.shape[1::-1], interpolation=cv2.INTER_NEAREST),
                                        cv2.COLORMAP_VIRIDIS))
    row = np.concatenate(panels, axis=1)
    scale = row.shape[1] / top.shape[1]
    top = cv2.resize(top, (row.shape[1], int(top.shape[0] * scale)))
    return np.concatenate([top, row], axis=0)


def build_report(source: str | Dataset, out: str | Path, audit_dir: str | None = None, thumbnails: int = 8) -> Path:
    """Write ``out/report.html`` (and its pictures); returns the page's path."""
    out = Path(out)
    dataset = open_dataset(source)
    claim_output(out, "report")
    manifest, manifest_url = dataset.manifest, dataset.url
    index = dataset.table("index").to_pylist()
    quarantine = dataset.table("quarantine").to_pylist()
    counts = manifest["counts"]
    parts = [f"<h1>{html.escape(manifest['dataset'])} dataset report</h1>",
             f"<p>{html.escape(manifest_url)}<br>format {html.escape(manifest['format'])}, config "
             f"{manifest['config_hash'][:12]}; dataset made by code {html.escape(str(manifest.get('code_version')))}"
             f"; this page built {time.strftime('%Y-%m-%d %H:%M %Z')} by code {html.escape(code_version())}</p>",
             _settings(manifest)]
    reconciled = (counts["input"] == counts["written"] + counts["quarantined"] and len(index) == counts["written"]
                  and len(quarantine) == counts["quarantined"])
    parts.append("<h2>Counts</h2>" + _table(
        ["", "manifest", "tables"],
        [["input", counts["input"], len(index) + len(quarantine)], ["written", counts["written"], len(index)],
         ["quarantined", counts["quarantined"], len(quarantine)]], check="count"))
    verdict = ("counts reconcile: input = written + quarantined, and the tables agree" if reconciled
               else "counts do not reconcile")
    parts.append(f'<p class="{"ok" if reconciled else "bad"}" data-check="reconciled">{verdict}</p>')
    if (kind := dataset_kind(manifest["dataset"])).full_size:
        panoramas = len({r["key"] for r in index if r.get("sat_index", 0) == 0})
        parts.append(f'<p data-check="full">{panoramas:,} panoramas written: {100 * panoramas / kind.full_size:.2f} '
                     f"% of {html.escape(kind.full_size_text)}</p>")
    if lacking := missing_split_lines(manifest["source"]):
        parts.append('<p class="bad" data-check="partial">Partial download (--allow-partial): split files '
                     f"missing: {html.escape('; '.join(lacking))}</p>")
    cities = sorted({r["city"] for r in index})
    roles = ("train", "val", "test")
    rows = [[c] + [sum(1 for r in index if r["city"] == c and r.get(p) == role) for p in ("same_area", "cross_area")
                   for role in roles] + [sum(1 for r in index if r["city"] == c)] for c in cities]
    parts.append("<h3>Per city and split</h3>" + _table(
        ["city"] + [f"{p}/{role}" for p in ("same_area", "cross_area") for role in roles] + ["all"], rows,
        check="city"))
    groups = Counter(r["group"] for r in index)
    parts.append("<h3>Per split group</h3>" + _table(["group", "samples"], sorted(groups.items())))
    by_reason: dict[str, list[dict]] = {}
    for q in quarantine:
        by_reason.setdefault(q["reason"], []).append(q)
    parts.append("<h2>Quarantined inputs</h2>" + (_table(
        ["reason", "count", "examples (file named)"],
        [[reason, len(qs), " | ".join(q["detail"] for q in qs[:3])] for reason, qs in sorted(by_reason.items())],
        check="reason") if quarantine else "<p>none</p>"))
    parts.append(_geometry(index, out))
    parts.append(_stages(manifest))
    if audit_dir:
        with open(Path(audit_dir) / "summary.csv", newline="") as f:
            audit = list(csv.DictReader(f))
        parts.append("<h2>Label audit</h2>" + _table(
            ["city", "split file", "kind", "count", "median px", "p99 px", "max px", "> 2 px"],
            [[a["city"], a["split_file"], a["kind"], a["count"], f"{float(a['median_px']):.2f}",
              f"{float(a['p99_px']):.2f}", f"{float(a['max_px']):.2f}", a["above_2px"]] for a in audit], left=3)
            + _audit_plots(Path(audit_dir)))
    step = max(len(index) // max(thumbnails, 1), 1)
    figures = []
    for r in index[::step][:thumbnails]:
        name = _jpeg(out / f"thumb_{len(figures)}.jpg", _thumbnail(dataset, r))
        figures.append(f'<figure><img src="{name}" alt="{html.escape(r["key"])}"><figcaption>{html.escape(r["key"])} '
                       f'({html.escape(r["city"])}, yaw {r["yaw"]:.1f} deg)</figcaption></figure>')
    parts.append("<h2>Samples</h2><p>panorama with north (red line), crop with camera and heading (red), the "
                 "tile's valid box (white), height map when present</p>"
                 f'<div class="grid">{"".join(figures)}</div>')
    page = out / "report.html"
    title = html.escape(manifest["dataset"])
    page.write_text(f"<!doctype html><html><head><meta charset=\"utf-8\">{CSP}<title>{title} "
                    f"report</title><style>{STYLE}</style></head><body>{''.join(parts)}</body></html>")
    return page


def _geometry(index: list[dict], out: Path) -> str:
    if not index:
        return "<h2>Geometry</h2><p>no samples</p>"
    rows = []
    for city in sorted({r["city"] for r in index}):
        rs = [r for r in index if r["city"] == city]
        valid = [r.get("sat_real_fraction", (r["sat_valid_x1"] - r["sat_valid_x0"]) *
                       (r["sat_valid_y1"] - r["sat_valid_y0"]) / r["sat_size"] ** 2) for r in rs]
        rows.append([city, len(rs), f"{np.median([r['gsd'] for r in rs]):.3f}",
                     f"{np.median([r['src_gsd'] for r in rs]):.4f}", f"{np.mean(valid):.3f}", f"{min(valid):.3f}"])
    size = float(index[0]["sat_size"])
    east = [(r["cam_x"] - size / 2) * r["gsd"] for r in index]
    north = [(size / 2 - r["cam_y"]) * r["gsd"] for r in index]
    reach = max(max(abs(v) for v in east + north), BEV_EXTENT_M / 2) * 1.1
    bev = ((-BEV_EXTENT_M / 2, "BEV grid"), (BEV_EXTENT_M / 2, ""))
    pictures = [
        _figure(svg_histogram(east, -reach, reach, "camera east of the crop centre (m)", "camera offset, east",
                              marks=bev, check="east"), f"dashed: the {BEV_EXTENT_M:g} m BEV grid's edges"),
        _figure(svg_histogram(north, -reach, reach, "camera north of the crop centre (m)", "camera offset, north",
                              marks=bev, check="north"), f"dashed: the {BEV_EXTENT_M:g} m BEV grid's edges"),
        _figure(svg_histogram([r["yaw"] for r in index], -180, 180, "heading of the stored panorama (deg)", "yaw",
                              check="yaw"), "0: north at the centre column")]
    if "camera_height_m" in index[0]:
        pictures.append(_figure(svg_histogram([r["camera_height_m"] for r in index], 0, 5, "camera height (m)",
                                              "camera height", check="height"), "from the panorama names"))
    else:
        pictures.append("<p>camera heights: not recorded in this layout</p>")
    return ("<h2>Geometry</h2>" + _table(["city", "samples", "crop GSD m/px", "source GSD m/px", "real imagery mean",
                                          "real imagery min"], rows)
            + '<div class="grid">' + "".join(pictures) + "</div>")


def model_identity(spec: dict, config: dict) -> str:
    """What a model stage's field is, as its stage describes it (``ModelStage.identity``); "-" for the
    images stage and for a stage this code does not know."""
    if spec["stage"] not in stage_names():
        return "-"
    return model_stage(spec["stage"]).identity(spec, config.get(spec["stage"], {}))


def _stages(manifest: dict) -> str:
    per_sample = manifest.get("bytes_per_sample", {})
    total = sum(per_sample.values())
    rows = []
    for member, spec in sorted(manifest["fields"].items()):
        fidelity = spec.get("fidelity", {}).get("mean_cosine_to_fp32")
        rows.append([member, spec["stage"], model_identity(spec, manifest["config"]),
                     str(spec.get("weights_sha256") or "-")[:12],
                     f"{fidelity:.5f}" if fidelity is not None else "-", f"{per_sample.get(member, 0) / 1e3:.1f}"])
    kind = dataset_kind(manifest["dataset"])
    estimate = (f"<p>about {total / 1e3:.0f} kB per sample: {total * kind.full_size / 1e9:.1f} GB for "
                f"{kind.full_size_text}</p>" if kind.full_size and total else "")
    return "<h2>Stages</h2><p>" + html.escape(", ".join(manifest["stages"])) + "</p>" + _table(
        ["member", "stage", "model", "weights sha256", "cosine to fp32", "kB / sample"], rows, left=3) + estimate
