"""verify as the last line of defence: shards whose manifest entries were made to match their damage
(size and sha256 restamped), and an index that lies. Every case is a problem line naming the file,
never a traceback, and the clean dataset stays OK."""

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.commands.verify import verify
from pipeline.storage.shards import iter_samples, write_tar

PIPELINE = str(Path(sys.executable).parent / "pipeline")


def _manifest(ds: Path) -> dict:
    return json.loads((ds / "manifest.json").read_text())


def _members(ds: Path, shard: dict) -> list[tuple[str, bytes]]:
    samples = iter_samples(io.BytesIO((ds / shard["url"]).read_bytes()))
    return [(f"{key}.{ext}", data) for key, members in samples for ext, data in members.items()]


def _restamp(ds: Path, i: int, members: list[tuple[str, bytes]] | None = None, raw: bytes | None = None) -> str:
    """Replace shard ``i`` by a tar of ``members`` (or by ``raw`` bytes) and make the manifest agree
    with it: only a look inside can tell."""
    import hashlib

    manifest = _manifest(ds)
    shard = manifest["shards"][i]
    path = ds / shard["url"]
    if raw is None:
        shard["bytes"], shard["sha256"] = write_tar(path, members)
    else:
        path.write_bytes(raw)
        shard["bytes"], shard["sha256"] = len(raw), hashlib.sha256(raw).hexdigest()
    (ds / "manifest.json").write_text(json.dumps(manifest))
    return shard["url"]


def _problems(ds: Path) -> list[str]:
    report = verify(str(ds / "manifest.json"))
    assert not report.ok
    return report.problems


def test_a_renamed_key_and_an_index_row_pointing_elsewhere(dataset_copy):
    shard = _manifest(dataset_copy)["shards"][0]
    members = _members(dataset_copy, shard)
    old = members[0][0].split(".")[0]
    renamed = [(n.replace(old, "Chicago_renamed", 1) if n.startswith(old + ".") else n, d) for n, d in members]
    renamed.sort(key=lambda m: m[0].split(".")[0])
    _restamp(dataset_copy, 0, renamed)
    problems = _problems(dataset_copy)
    assert any(f"key {old} is in no images shard" in p for p in problems), problems
    assert any("sample Chicago_renamed is not in" in p and "index.parquet" in p for p in problems), problems


def test_an_index_row_naming_another_shard(dataset_copy):
    table = pq.read_table(dataset_copy / "index.parquet")
    shards = table["shard"].to_pylist()
    other = next(s for s in shards if s != shards[0])
    shards[0] = other
    table = table.set_column(table.schema.get_field_index("shard"), "shard", pa.array(shards))
    pq.write_table(table, dataset_copy / "index.parquet")
    problems = _problems(dataset_copy)
    key = table["key"][0].as_py()
    assert any(f"key {key} belongs to shard {other}" in p for p in problems), problems


def test_duplicate_members_non_tars_truncated_members_and_deep_json(dataset_copy):
    manifest = _manifest(dataset_copy)
    members = _members(dataset_copy, manifest["shards"][0])
    url0 = _restamp(dataset_copy, 0, [members[0], *members])  # the first member twice
    tar1 = (dataset_copy / manifest["shards"][1]["url"]).read_bytes()
    url1 = _restamp(dataset_copy, 1, raw=b"\x89PNG not a tar at all" * 100)
    url2 = _restamp(dataset_copy, 2, raw=tar1[: 512 + 700])  # a header, then 700 of its member's bytes
    deep = _members(dataset_copy, manifest["shards"][3])
    deep = [(n, b"[" * 100_000 + b"]" * 100_000) if n.endswith(".json") else (n, d) for n, d in deep]
    url3 = _restamp(dataset_copy, 3, deep)
    problems = _problems(dataset_copy)
    text = "\n".join(problems)
    assert f"{url0}" in text and "appears twice" in text
    assert any(url1 in p and "tar" in p for p in problems), problems
    assert any(url2 in p and ("end" in p or "tar" in p) for p in problems), problems
    assert any(url3 in p and "nested too deeply" in p for p in problems), problems
    run = subprocess.run([PIPELINE, "verify", str(dataset_copy / "manifest.json")], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 1 and "Traceback" not in run.stderr and url1 in run.stderr, run.stderr


def test_a_missing_shard_and_a_fifo_named_like_one(dataset_copy):
    manifest = _manifest(dataset_copy)
    missing, fifo = (dataset_copy / manifest["shards"][i]["url"] for i in (0, 1))
    missing.unlink()
    fifo.unlink()
    os.mkfifo(fifo)
    run = subprocess.run([PIPELINE, "verify", str(dataset_copy / "manifest.json")], capture_output=True, text=True,
                         timeout=120)  # a FIFO opened for reading would wait for a writer for ever
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    assert f"{manifest['shards'][0]['url']}: missing" in run.stderr
    assert manifest["shards"][1]["url"] in run.stderr and "not a regular file" in run.stderr


def test_the_clean_dataset_has_no_problem(small_dataset):
    report = verify(str(small_dataset / "manifest.json"))
    assert report.ok and report.samples == _manifest(small_dataset)["counts"]["written"], report.problems


def test_inspect_and_report_read_shards_only_through_the_checked_reader(dataset_copy, tmp_path):
    """A shard that is a symlink out of the dataset, or whose bytes changed, is never drawn."""
    manifest = _manifest(dataset_copy)
    table = pq.read_table(dataset_copy / "index.parquet", columns=["key", "shard"]).to_pylist()
    first = table[0]
    outside = tmp_path / "elsewhere.tar"
    shard = dataset_copy / first["shard"]
    outside.write_bytes(shard.read_bytes())
    shard.unlink()
    shard.symlink_to(outside)
    png = tmp_path / "k.png"
    run = subprocess.run([PIPELINE, "inspect", str(dataset_copy / "manifest.json"), "--key", first["key"], "--out",
                          str(png)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "outside the dataset" in run.stderr and not png.exists(), run.stderr
    shard.unlink()
    data = bytearray(outside.read_bytes())
    data[700] ^= 0xFF
    shard.write_bytes(bytes(data))
    run = subprocess.run([PIPELINE, "report", str(dataset_copy / "manifest.json"), "--out", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=300)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1 and len(lines) == 1 and "corrupted shard" in lines[0], run.stderr
    assert manifest["shards"][0]["url"] in lines[0] or first["shard"] in lines[0]
