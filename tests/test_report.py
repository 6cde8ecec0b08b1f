"""`pipeline report`: rendered by a real headless Chromium; no console message, no request that
leaves the report's folder, and the counts it shows are the index's."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from tests.conftest import built_once, model_config, run_prepare, run_source

PIPELINE = str(Path(sys.executable).parent / "pipeline")
BROWSER = shutil.which("chromium-headless-shell") or shutil.which("chromium")
ARTEFACTS = Path(os.environ.get("VB_TEST_ARTEFACTS", Path(__file__).resolve().parents[1] / ".test-artefacts"))


def _render(page: Path, shot: Path, tmp: Path) -> tuple[str, str, set[str]]:
    """(stderr console lines, the DOM after load, every URL the browser requested)."""
    assert BROWSER, ".ci/run installs chromium-headless-shell (Debian); install it to run this test"
    net = tmp / "net.json"
    common = [BROWSER, "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--user-data-dir={tmp / 'profile'}",
              "--host-resolver-rules=MAP * ~NOTFOUND"]  # a request that would leave is logged, never sent
    shot_run = subprocess.run([*common, f"--screenshot={shot}", "--window-size=1400,2400", "--enable-logging=stderr",
                               "--v=0", f"--log-net-log={net}", page.as_uri()], capture_output=True, text=True,
                              timeout=120)
    dom = subprocess.run([*common, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120).stdout
    events = json.loads(net.read_text())["events"]
    urls = {e["params"]["url"] for e in events if "url" in e.get("params", {})}
    console = [line for line in shot_run.stderr.splitlines() if "CONSOLE" in line]
    return "\n".join(console), dom, urls


@pytest.fixture(scope="module")
def report_dataset(vigor_world, tiny_models, tmp_path_factory):
    """The world with one truncated panorama, prepared with images, DINOv2 and heights."""
    def build(out: Path) -> None:
        root = out.parent / "report_world"
        shutil.rmtree(root, ignore_errors=True)
        shutil.copytree(vigor_world, root)
        pano = sorted((root / "Seattle" / "panorama").iterdir())[0]
        pano.write_bytes(pano.read_bytes()[:1000])
        run_prepare(root, out, model_config(tiny_models, "max_error_rate=1.0"), stages=("images", "dinov2", "height"))

    return built_once(tmp_path_factory, "report_dataset", build)[0]


@pytest.fixture(scope="module")
def cvfm_pairs(dressd_world, tmp_path_factory):
    return built_once(tmp_path_factory, "report_cvfm", lambda out: run_source(
        "cvfm", dressd_world, out, "shard_size=4", "pano.height=256", "pano.width=512", "sat.size=320",
        "sat.gsd=0.24"))[0]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["vigor", "cvfm"])
def test_report_renders_in_a_browser_with_the_index_counts(which, report_dataset, cvfm_pairs, tmp_path):
    manifest = (report_dataset if which == "vigor" else cvfm_pairs) / "manifest.json"
    out = tmp_path / "report"
    audit = tmp_path / "audit"
    if which == "vigor":
        subprocess.run([PIPELINE, "audit-labels", "--root", str(json.loads(manifest.read_text())["source"]["root"]),
                        "--out", str(audit)], check=True, capture_output=True, timeout=300)
    run = subprocess.run([PIPELINE, "report", str(manifest), "--out", str(out), "--thumbnails", "4",
                          *(("--audit", str(audit)) if which == "vigor" else ())],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    page = out / "report.html"
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTEFACTS / f"report-{which}.png"
    console, dom, urls = _render(page, shot, tmp_path)
    assert console == ""  # no script, no error, no warning
    pictures = re.findall(r'src="([^"]+)"', dom)
    assert pictures and all("/" not in p and ":" not in p and (out / p).is_file() for p in pictures), pictures
    assert urls == set(), urls  # no network request (file:// reads inside the folder are not logged)
    control = tmp_path / "control.html"  # the same check sees a page that does reach out
    control.write_text('<html><body><img src="https://example.invalid/x.png"></body></html>')
    assert "https://example.invalid/x.png" in _render(control, tmp_path / "control.png", tmp_path)[2]
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (2400, 1400) and image.std() > 10
    index = pq.read_table(manifest.parent / "index.parquet").to_pylist()
    shown = dict(re.findall(r'data-check="count-(\w+)-tables">(\d+)<', dom))
    assert int(shown["written"]) == len(index)
    assert int(shown["quarantined"]) == pq.read_table(manifest.parent / "quarantine.parquet").num_rows
    per_city = dict(re.findall(r'data-check="city-(\w+)-all">(\d+)<', dom))
    assert {c: int(n) for c, n in per_city.items()} == {c: sum(r["city"] == c for r in index)
                                                         for c in {r["city"] for r in index}}
    assert "counts reconcile" in dom and dom.count("<figure><img") >= 4
    text = page.read_text()
    assert "<script" not in text.lower() and "http://" not in text and "https://" not in text
    for section in ("Settings", "Counts", "Quarantined inputs", "Geometry", "Stages", "Samples"):
        assert f"<h2>{section}</h2>" in dom, section
    plot = re.search(r'<svg[^>]*data-check="plot-east".*?</svg>', dom, re.S).group(0)
    assert f"(n = {len(index)}" in plot and ">count</text>" in plot and "camera east of the crop centre (m)" in plot
    assert "BEV grid" in plot and re.search(r">-?\d+</text>", plot)  # tick labels on the axes
    thumbs = sorted(out.glob("thumb_*.jpg"))
    assert thumbs and all(t.stat().st_size < 150_000 for t in thumbs)
    if which == "vigor":
        assert "Label audit" in dom and "semi-positive" in dom
        assert 'data-check="plot-audit-' in dom and "DINOv2, " in dom and "ground anchored at -3.0 m" in dom
        assert re.search(r"panoramas written: [\d.]+ % of VIGOR's 105,214 panoramas", dom)


@pytest.mark.slow
def test_report_and_audit_over_http(report_dataset, vigor_world, tmp_path):
    """Both tools read through fsspec: an HTTP mirror gives the local figures."""
    import functools
    import threading
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    from pipeline.commands.audit_labels import audit_labels
    from pipeline.commands.report import build_report

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    servers = []
    for folder in (report_dataset, vigor_world):
        server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
    data_url, world_url = (f"http://127.0.0.1:{s.server_address[1]}" for s in servers)
    try:
        remote, local = audit_labels(world_url), audit_labels(str(vigor_world))
        assert remote.summary() == local.summary() and len(remote.rows) == len(local.rows) > 0
        page = build_report(f"{data_url}/manifest.json", tmp_path / "report", thumbnails=2)
        written = re.search(r'data-check="count-written-tables">(\d+)<', page.read_text()).group(1)
        assert int(written) == pq.read_table(report_dataset / "index.parquet").num_rows
    finally:
        for server in servers:
            server.shutdown()


def test_strings_from_a_dataset_never_become_markup(dataset_copy, tmp_path):
    """A stage name with HTML is refused by the manifest schema; HTML in a quarantine row's text (it
    quotes the label line) is escaped; the page forbids scripts whatever slips through."""
    import pyarrow as pa

    from pipeline.commands.report import build_report
    from pipeline.storage.manifest import ManifestError, load_manifest

    manifest_path = dataset_copy / "manifest.json"
    original = manifest_path.read_text()
    hostile = json.loads(original)
    hostile["stages"] = ["images", "<img src=x onerror=alert(1)>"]
    manifest_path.write_text(json.dumps(hostile))
    with pytest.raises(ManifestError, match="schema violation at stages/1"):
        load_manifest(str(manifest_path))
    hostile = json.loads(original)
    hostile["shards"][0]["group"] = "g<script>"
    manifest_path.write_text(json.dumps(hostile))
    with pytest.raises(ManifestError, match="schema violation at shards/0/group"):
        load_manifest(str(manifest_path))
    manifest_path.write_text(original)
    row = {"key": "Chicago:<b>x</b>", "source": "labels.txt:1", "reason": "bad_label_line",
           "detail": "labels.txt:1: panorama name '<script>alert(1)</script>' is not '<panoid>,<lat>,<lon>,.jpg'",
           "stage": "source"}
    pq.write_table(pa.Table.from_pylist([row]), dataset_copy / "quarantine.parquet")
    page = build_report(str(manifest_path), tmp_path / "report", thumbnails=1).read_text()
    assert "<script" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "Content-Security-Policy" in page and "default-src 'none'" in page
