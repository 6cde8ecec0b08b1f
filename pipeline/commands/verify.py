"""`pipeline verify`: checksums, counts, schema, and that every sample decodes."""

from __future__ import annotations

import io
import tarfile
from dataclasses import dataclass, field

from tqdm import tqdm

from pipeline.storage.dataset import Dataset, open_dataset
from pipeline.storage.members import decode_member
from pipeline.storage.remote import ShardChecksumError, read_parquet
from pipeline.storage.shards import DuplicateMemberError, iter_samples
from viewbridge.errors import UserError


@dataclass
class VerifyReport:
    shards: int = 0  # tar files (every part of every stage)
    samples: int = 0  # distinct samples (the images stage's), not sample copies across stages
    bytes: int = 0
    stages: dict[str, int] = field(default_factory=dict)  # stage -> samples it holds
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _fields_by_stage(manifest: dict) -> dict[str, set[str]]:
    stages: dict[str, set[str]] = {}
    for ext, spec in manifest["fields"].items():
        stages.setdefault(spec["stage"], set()).add(ext)
    return stages


def check_shard(dataset: Dataset, shard: dict, decode: bool = True) -> tuple[list[str], str | None]:
    """(keys found, in file order; first problem or None) for one shard. Reads at most its listed
    bytes (+1); every damage (missing, not a tar, a member past the end, a duplicate member, an
    undecodable member) is a problem naming the file, never an exception."""
    url = dataset.shard_url(shard["url"])
    keys: list[str] = []
    try:
        data = dataset.read_shard(shard)  # the one checked read: inside the dataset, size and sha256
    except FileNotFoundError:
        return keys, f"{url}: missing (the manifest lists {shard['bytes']} bytes)"
    except ShardChecksumError as err:
        return keys, str(err)
    except (UserError, OSError) as err:
        return keys, f"{url}: could not be read ({str(err).splitlines()[0][:600]})"
    expected = _fields_by_stage(dataset.manifest).get(shard["stage"], set())
    try:
        for key, members in iter_samples(io.BytesIO(data), url):
            keys.append(key)
            missing = expected - set(members)
            if missing:
                return keys, f"{url}: sample {key} lacks {', '.join(sorted(missing))}"
            if decode:
                for ext, payload in members.items():
                    decode_member(ext, payload)
    except DuplicateMemberError as err:
        return keys, str(err)
    except (UserError, tarfile.TarError, OSError, RecursionError) as err:
        return keys, f"{url}: sample {len(keys)}: {str(err).splitlines()[0][:200]}"
    if len(keys) != shard["nsamples"]:
        return keys, f"{url}: {len(keys)} samples, manifest says {shard['nsamples']}"
    return keys, None


def _listed(problems: list[str], what: str, items: list[str], limit: int = 5) -> None:
    """Up to ``limit`` problem lines of one kind, then one line with how many more."""
    problems.extend(items[:limit])
    if len(items) > limit:
        problems.append(f"... and {len(items) - limit} more {what}")


def check_index(index_url: str, index: dict[str, str], allowed_extra: set[str],
                found: dict[str, dict[str, list[str]]], name_of: dict[str, str]) -> list[str]:
    """Every key of the index in each stage exactly once, in the shard the index names; no sample in a
    shard that neither the index nor the quarantine table (a sample dropped by a model stage) accounts
    for. ``index``: key -> its images part's URL; ``found``: stage -> key -> the URL of each part holding
    it; ``name_of``: part URL -> shard name (every stage's parts of a shard share it)."""
    problems: list[str] = []
    for stage, where in sorted(found.items()):
        absent = [f"{index_url}: key {k} is in no {stage} shard" for k in index if k not in where]
        twice = [f"{index_url}: key {k} appears {len(v)} times in the {stage} shards ({', '.join(sorted(set(v)))})"
                 for k, v in where.items() if len(v) > 1]
        moved = [f"{index_url}: key {k} belongs to shard {index[k]}, found in the {stage} shard {v[0]}"
                 for k, v in where.items()
                 if len(v) == 1 and k in index and not _same_shard(stage, v[0], index[k], name_of)]
        unknown = [f"shard {v[0]}: sample {k} is not in {index_url}" for k, v in where.items()
                   if k not in index and k not in allowed_extra]
        for what, items in (("missing keys", absent), ("repeated keys", twice), ("keys in other shards", moved),
                            ("unlisted samples", unknown)):
            _listed(problems, what, items)
    return problems


def _same_shard(stage: str, found: str, indexed: str, name_of: dict[str, str]) -> bool:
    """The index names the images part itself; another stage's part must belong to the same shard."""
    return found == indexed if stage == "images" else name_of.get(found) == name_of.get(indexed, indexed)


def _read_table(dataset: Dataset, name: str, columns: list[str], report: VerifyReport):
    url = dataset.table_url(name)
    try:
        return read_parquet(url, columns=columns)
    except FileNotFoundError:
        report.problems.append(f"{url}: missing")
    except (UserError, OSError, ValueError, KeyError) as err:
        report.problems.append(f"{url}: not a readable Parquet table ({str(err).splitlines()[0][:120]})")
    return None


def verify(source: str | Dataset, decode: bool = True, progress: bool = False) -> VerifyReport:
    """Check a prepared dataset; problems name the file at fault."""
    dataset = open_dataset(source)
    manifest, manifest_url = dataset.manifest, dataset.url
    report = VerifyReport()
    counts = manifest["counts"]
    if counts["input"] != counts["written"] + counts["quarantined"]:
        report.problems.append(f"{manifest_url}: counts do not add up: input {counts['input']} != "
                               f"written {counts['written']} + quarantined {counts['quarantined']}")
    index = _read_table(dataset, "index", ["key", "shard"], report)
    quarantine = _read_table(dataset, "quarantine", ["key"], report)
    for name, table, expected in (("index", index, counts["written"]), ("quarantine", quarantine,
                                                                          counts["quarantined"])):
        if table is not None and table.num_rows != expected:
            report.problems.append(f"{dataset.table_url(name)}: {table.num_rows} rows, manifest counts {expected}")
    per_stage: dict[str, int] = {}
    found: dict[str, dict[str, list[str]]] = {}
    name_of = {s["url"]: s["name"] for s in manifest["shards"]}
    for shard in tqdm(manifest["shards"], desc="verify", unit="shard", disable=not progress):
        keys, problem = check_shard(dataset, shard, decode)
        report.shards += 1
        report.samples += len(keys) if shard["stage"] == "images" else 0
        report.bytes += shard["bytes"]
        per_stage[shard["stage"]] = per_stage.get(shard["stage"], 0) + shard["nsamples"]
        where = found.setdefault(shard["stage"], {})
        for key in keys:
            where.setdefault(key, []).append(shard["url"])
        if problem:
            report.problems.append(problem)
    report.stages = per_stage
    for stage, n in per_stage.items():
        if n != counts["written"]:
            report.problems.append(f"{manifest_url}: stage {stage} holds {n} samples, "
                                   f"{counts['written']} were written")
    if index is not None:
        keys_of = dict(zip(index["key"].to_pylist(), index["shard"].to_pylist(), strict=True))
        extra = set(quarantine["key"].to_pylist()) if quarantine is not None else set()
        report.problems.extend(check_index(dataset.table_url("index"), keys_of, extra, found, name_of))
    return report
