"""Bad input becomes a quarantine row with a stable reason naming the file; counts add up."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.commands.verify import verify
from pipeline.prepare.sources.vigor import LayoutError, read_vigor
from pipeline.stream import open_stream
from tests.conftest import SMALL, run_prepare, small_config

LABELS = "splits__corrected"


def _label_file(root: Path, city: str, name: str = "same_area_balanced_train") -> Path:
    return root / LABELS / city / f"{name}__corrected.txt"


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _write(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines))


def _pano(root: Path, line: str) -> Path:
    city = next(c for c in ("NewYork", "Seattle", "SanFrancisco", "Chicago")
                if (root / c / "panorama" / line.split()[0]).exists())
    return root / city / "panorama" / line.split()[0]


def _jpeg_declaring(data: bytes, width: int, height: int) -> bytes:
    """The JPEG with its start-of-frame rewritten to declare another size (the scan is unchanged)."""
    pos = 2
    while data[pos + 1] not in (0xC0, 0xC1, 0xC2):
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return data[:pos + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[pos + 9:]


@pytest.fixture
def corrupted(world_copy):
    """One input per reason code; returns (root, {key or source fragment: reason})."""
    root = world_copy
    expect = {}
    train = _label_file(root, "Chicago")
    lines = _lines(train)
    # truncated JPEG
    p = _pano(root, lines[0])
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    expect[f"Chicago_{lines[0].split(',')[0]}"] = ("truncated_file", p.name)
    # zero-byte panorama
    p = _pano(root, lines[1])
    p.write_bytes(b"")
    expect[f"Chicago_{lines[1].split(',')[0]}"] = ("empty_file", p.name)
    # not an image
    p = _pano(root, lines[2])
    p.write_bytes(b"<html>not a jpeg</html>")
    expect[f"Chicago_{lines[2].split(',')[0]}"] = ("decode_error", p.name)
    # unexpected size
    p = _pano(root, lines[3])
    cv2.imwrite(str(p), np.zeros((512, 1024, 3), np.uint8))
    expect[f"Chicago_{lines[3].split(',')[0]}"] = ("bad_size", p.name)
    used = {ln.split()[0] for ln in lines[:4]}
    spare = [ln for ln in _lines(_label_file(root, "Chicago", "pano_label_balanced")) if ln.split()[0] not in used]
    # a header that declares an enormous image: refused from the header, nothing decoded
    p = _pano(root, spare[0])
    p.write_bytes(_jpeg_declaring(p.read_bytes(), 60000, 60000))
    expect[f"Chicago_{spare[0].split(',')[0]}"] = ("bad_size", "60000 x 60000")
    # a panorama id with a dot (webdataset would split the key): refused in every split file
    old_id = spare[1].split(",")[0]
    new_id = old_id[:5] + "." + old_id[6:]
    p = _pano(root, spare[1])
    p.rename(p.with_name(p.name.replace(old_id, new_id)))
    for label in (root / LABELS / "Chicago").glob("*.txt"):
        label.write_text(label.read_text().replace(old_id, new_id))
    expect[f"Chicago_{new_id}"] = ("unsafe_key", new_id)
    ny = _label_file(root, "NewYork")
    ny_lines = _lines(ny)
    # missing panorama
    p = _pano(root, ny_lines[0])
    p.unlink()
    expect[f"NewYork_{ny_lines[0].split(',')[0]}"] = ("missing_file", p.name)
    # missing positive satellite (the tile may be shared: remove it for every line that uses it)
    sat = ny_lines[1].split()[1]
    (root / "NewYork" / "satellite" / sat).unlink()
    for ln in _lines(root / LABELS / "NewYork" / "pano_label_balanced__corrected.txt"):
        if ln.split()[1] == sat:
            expect.setdefault(f"NewYork_{ln.split(',')[0]}", ("missing_file", sat))
    # malformed label lines and a duplicate panorama, appended to Seattle's train file
    sea = _label_file(root, "Seattle")
    sea_lines = _lines(sea)
    short = " ".join(sea_lines[0].split()[:9])
    bad_delta = sea_lines[0].split()
    bad_delta[2] = "north"
    bad_delta[0] = "Zz" + bad_delta[0][2:]
    _write(sea, sea_lines + [short, " ".join(bad_delta), sea_lines[1]])
    n = len(sea_lines)
    expect[f"{sea}:{n + 1}"] = ("bad_label_line", "13 whitespace-separated fields")
    expect[f"{sea}:{n + 2}"] = ("bad_label_line", "non-numeric delta")
    expect[f"{sea}:{n + 3}"] = ("duplicate_key", sea_lines[1].split()[0])
    return root, expect


def test_each_reason_is_quarantined_and_counts_reconcile(corrupted, tmp_path):
    root, expect = corrupted
    out = tmp_path / "out"
    result = run_prepare(root, out, small_config("max_error_rate=1.0"))
    rows = pq.read_table(out / "quarantine.parquet").to_pylist()
    for target, (reason, named) in expect.items():
        match = [r for r in rows if r["key"] == target or r["source"] == target]
        assert match, f"no quarantine row for {target}"
        assert match[0]["reason"] == reason
        assert named in match[0]["detail"]
    assert {r["reason"] for r in rows} == {"truncated_file", "empty_file", "decode_error", "bad_size",
                                           "missing_file", "bad_label_line", "duplicate_key", "unsafe_key"}
    c = result.counts
    assert c["input"] == c["written"] + c["quarantined"]
    assert c["quarantined"] == len(rows) == len(expect)
    assert c["input"] == 32 + 3  # 32 panoramas + 2 malformed lines + 1 duplicate line
    assert sum(result.by_reason.values()) == c["quarantined"]
    assert pq.read_table(out / "index.parquet").num_rows == c["written"]
    assert verify(str(out / "manifest.json")).ok  # every written key is readable by every reader
    stream = open_stream(str(out / "manifest.json"), "all", fields=("meta",), batch_size=4, shuffle=False)
    keys = [k for b in stream for k, pad in zip(b["key"], b["is_pad"].tolist(), strict=True) if not pad]
    assert sorted(keys) == sorted(r["key"] for r in pq.read_table(out / "index.parquet").to_pylist())


def test_enormous_header_is_refused_before_decoding_in_bounded_memory(vigor_world, tmp_path):
    """An image declaring 20000 x 20000 px (1.2 GB decoded) is bad_size from its header alone."""
    import zlib

    rows = zlib.compressobj()
    body = b"".join(rows.compress(b"\0" * (1 + 20000 * 3)) for _ in range(20000)) + rows.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = (20000).to_bytes(4, "big") * 2 + bytes([8, 2, 0, 0, 0])
    png = tmp_path / "huge.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b""))
    probe = ("import resource, sys\n"
             "from pipeline.prepare import source_images\n"
             "from pipeline.storage.records import BadInput\n"
             "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
             "data = open(sys.argv[1], 'rb').read()\n"
             "for expected in ((640, 640), None):\n"
             "    try:\n"
             "        source_images.decode(data, sys.argv[1], expected)\n"
             "    except BadInput as err:\n"
             "        print(err.reason, err.detail)\n"
             "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024, 'MB')\n")
    run = subprocess.run([sys.executable, "-c", probe, str(png)], capture_output=True, text=True, timeout=120)
    lines = run.stdout.splitlines()
    assert lines[0].startswith("bad_size") and "20000 x 20000" in lines[0], run.stderr
    assert lines[1].startswith("bad_size") and "more than" in lines[1]
    assert int(lines[2].split()[0]) < 100  # nothing near the 1.2 GB a decode would take


@pytest.mark.slow
def test_max_error_rate_fails_the_job_without_a_manifest(corrupted, tmp_path):
    root, _ = corrupted
    out = tmp_path / "out"
    cmd = [str(Path(sys.executable).parent / "pipeline"), "prepare", "--dataset", "vigor", "--root",
           str(root), "--out", str(out), "--workers", "1", "--no-progress", "--max-error-rate", "0.05",
           "--set", "pano.height=128", "--set", "pano.width=256", "--set", "sat.size=128"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1
    assert "truncated_file" in run.stdout  # the summary's quarantine reasons
    lines = run.stderr.strip().splitlines()  # the cluster's address, then the one error line
    errors = [line for line in lines if line.startswith("Error")]
    assert errors == lines[-1:] and errors[0].startswith("Error: NO MANIFEST: error rate") and str(out) in errors[0]
    assert not [line for line in lines if "Warning" in line or "INFO" in line]
    assert not (out / "manifest.json").exists()
    assert (out / "quarantine.parquet").exists()


def test_wrong_root_says_what_is_expected(tmp_path):
    with pytest.raises(LayoutError, match="splits__corrected/<City>/ or splits/<City>/"):
        read_vigor(str(tmp_path))
    with pytest.raises(LayoutError, match="dataset root not found"):
        read_vigor(str(tmp_path / "nope"))


@pytest.mark.slow
def test_partial_download_prepares_what_is_there(world_copy, tmp_path):
    for city in ("SanFrancisco", "Chicago"):
        shutil.rmtree(world_copy / city)
    result = run_prepare(world_copy, tmp_path / "out")
    assert result.info["missing_cities"] == ["SanFrancisco", "Chicago"]
    assert result.info["missing_splits"] == ["cross_area/test"]
    assert result.counts["written"] == 16
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["splits"]["cross_area/test"] == []
    assert manifest["source"]["missing_cities"] == ["SanFrancisco", "Chicago"]


def test_label_files_with_a_bom_and_crlf_lose_nothing(vigor_world, world_copy):
    """Real label files come with a UTF-8 byte-order mark, CRLF line ends and trailing blanks: the
    source index is the same as from the clean files (no panorama 'missing', no role changed)."""
    clean = read_vigor(str(vigor_world), "auto")
    for path in sorted((world_copy / LABELS).rglob("*.txt")):
        text = path.read_text()
        path.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(line + "  " for line in text.split("\n")).encode() + b"\r\n")
    dirty = read_vigor(str(world_copy), "auto")
    assert not dirty.quarantine and len(dirty.samples) == len(clean.samples) == 32
    assert [(s.key, s.roles) for s in dirty.samples] == [(s.key, s.roles) for s in clean.samples]


def _quarantined(out: Path) -> dict[str, list[dict]]:
    by_reason: dict[str, list[dict]] = {}
    for row in pq.read_table(out / "quarantine.parquet").to_pylist():
        by_reason.setdefault(row["reason"], []).append(row)
    return by_reason


@pytest.mark.slow
def test_label_values_that_no_camera_can_have_are_quarantined(world_copy, tmp_path):
    """NaN and infinite deltas, a NaN latitude, and a delta that puts the camera 5000 px outside its
    640 px tile parse as numbers: each gets its own reason, and nothing else is lost."""
    label = world_copy / "splits__corrected" / "Chicago" / "same_area_balanced_train__corrected.txt"
    lines = label.read_text().splitlines()
    fields = [line.split() for line in lines[:4]]
    fields[0][2] = "nan"
    fields[1][3] = "-inf"
    fields[2][2] = "5000.0"
    name = fields[3][0].split(",")
    fields[3][0] = ",".join([name[0], "nan", *name[2:]])
    label.write_text("\n".join([" ".join(f) for f in fields] + lines[4:]))
    out = tmp_path / "out"
    result = run_prepare(world_copy, out, small_config("max_error_rate=0.5"))
    reasons = _quarantined(out)
    assert sorted((r, len(v)) for r, v in reasons.items()) == [("bad_label_value", 3), ("camera_outside_tile", 1)]
    assert all(f"{label}:{i}" in row["detail"] for i, row in zip((1, 2, 4), reasons["bad_label_value"], strict=True))
    assert "outside its 640 x 640 pixels" in reasons["camera_outside_tile"][0]["detail"]
    c = result.counts
    # the three refused lines are inputs of their own; their panoramas still come in through the
    # cross-area list, which names them with sound values; the camera outside its tile does not
    assert (c["input"], c["written"], c["quarantined"]) == (35, 31, 4)
    assert verify(str(out / "manifest.json")).ok


@pytest.mark.slow
def test_dressd_split_values_and_a_panorama_named_far_from_its_tile(dressd_world, tmp_path):
    from tests.conftest import run_source

    root = tmp_path / "dressd"
    shutil.copytree(dressd_world, root)
    split = root / "split_slice_loc" / "Chicago" / "same_area_balanced_train.txt"
    name, *rands = split.read_text().split()
    split.write_text(" ".join([name, "nan", rands[1], rands[2]]))
    city = root / "split_slice_loc" / "Tokyo"
    far = next(iter(sorted((root / "Tokyo" / "panorama").iterdir())))
    parts = far.name.split(",")
    moved = ",".join([parts[0], parts[1], f"{float(parts[2]) + 1.0:.6f}", *parts[3:]])  # 111 km north
    far.rename(far.with_name(moved))
    depth = root / "Tokyo" / "depth" / "North" / far.name.replace(".jpg", ".depthmap.jpg")
    depth.rename(depth.with_name(moved.replace(".jpg", ".depthmap.jpg")))
    for f in city.iterdir():
        f.write_text(f.read_text().replace(far.name, moved))
    out = tmp_path / "out"
    result = run_source("dressd", root, out, "max_error_rate=0.5", "pano.height=128", "pano.width=256",
                        "sat.size=128", "sat.gsd=0.6")
    reasons = _quarantined(out)
    assert sorted(reasons) == ["bad_label_value", "camera_outside_tile"], reasons
    assert str(split) in reasons["bad_label_value"][0]["detail"]
    outside = reasons["camera_outside_tile"][0]["detail"]
    assert moved in outside and "km" not in outside and int(outside.rsplit("(", 1)[1].split(" m")[0]) > 100_000
    c = result.counts
    assert c["input"] == c["written"] + c["quarantined"] and verify(str(out / "manifest.json")).ok


@pytest.mark.slow
def test_an_overlong_label_line_is_one_quarantine_row(world_copy, tmp_path):
    label = world_copy / "splits__corrected" / "Seattle" / "same_area_balanced_test__corrected.txt"
    label.write_text(label.read_text() + "\n" + "x" * 100_000 + " 1 2")
    result = run_prepare(world_copy, tmp_path / "out")
    rows = _quarantined(tmp_path / "out")["bad_label_line"]
    assert len(rows) == 1 and "a line of 100004 characters" in rows[0]["detail"] and len(rows[0]["key"]) < 80
    assert result.counts["written"] == 32 and result.counts["input"] == 33


@pytest.mark.slow
def test_a_city_without_its_train_split_file_is_named_and_refused_unless_allowed(world_copy, tmp_path):
    """One city's same-area train file missing: its training panoramas would leave the split without a
    word. The dry run names the file, the job refuses, ``--allow-partial`` records it in the manifest."""
    (world_copy / "splits__corrected" / "Chicago" / "same_area_balanced_train__corrected.txt").unlink()
    cli = [str(Path(sys.executable).parent / "pipeline"), "prepare", "--dataset", "vigor", "--root", str(world_copy),
           "--workers", "1", "--no-progress", *[a for s in SMALL for a in ("--set", s)]]
    expected = "splits__corrected/Chicago/same_area_balanced_train.txt"
    dry = subprocess.run([*cli, "--out", str(tmp_path / "dry"), "--dry-run"], capture_output=True, text=True)
    assert dry.returncode == 0 and expected in dry.stdout and "--allow-partial" in dry.stdout
    refused = subprocess.run([*cli, "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert expected in refused.stderr and "--allow-partial" in refused.stderr and len(refused.stderr.splitlines()) == 1
    assert not (tmp_path / "out").exists()
    allowed = subprocess.run([*cli, "--out", str(tmp_path / "out"), "--allow-partial"], capture_output=True, text=True)
    assert allowed.returncode == 0, allowed.stderr
    assert expected in allowed.stdout
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert [Path(p).name for p in manifest["source"]["missing_split_files"]["Chicago"]] == [
        "same_area_balanced_train.txt"]
    assert list(manifest["source"]["missing_split_files"]) == ["Chicago"]
