"""`pipeline verify`: checksums, counts, schema, and that every sample decodes."""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field

from tqdm import tqdm

from pipeline.dataset import Dataset, open_dataset
from pipeline.members import MemberError, decode_member
from pipeline.remote import UnsafeManifestError, check_inside, read_parquet, read_url
from pipeline.shards import iter_samples


@dataclass
class VerifyReport:
    shards: int = 0
    samples: int = 0
    bytes: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _fields_by_stage(manifest: dict) -> dict[str, set[str]]:
    stages: dict[str, set[str]] = {}
    for ext, spec in manifest["fields"].items():
        stages.setdefault(spec["stage"], set()).add(ext)
    return stages


def check_shard(dataset: Dataset, shard: dict, decode: bool = True) -> tuple[int, str | None]:
    """(samples found, first problem or None) for one shard; reads at most its listed bytes (+1)."""
    url = dataset.shard_url(shard["url"])
    try:
        check_inside(url, dataset.url)
    except UnsafeManifestError as err:
        return 0, str(err)
    data = read_url(url, max_bytes=shard["bytes"])
    if len(data) != shard["bytes"]:
        return 0, f"{url}: {len(data)} bytes, manifest says {shard['bytes']}"
    digest = hashlib.sha256(data).hexdigest()
    if digest != shard["sha256"]:
        return 0, f"{url}: sha256 {digest[:12]}... does not match the manifest's {shard['sha256'][:12]}..."
    expected = _fields_by_stage(dataset.manifest).get(shard["stage"], set())
    count = 0
    try:
        for key, members in iter_samples(io.BytesIO(data)):
            count += 1
            missing = expected - set(members)
            if missing:
                return count, f"{url}: sample {key} lacks {', '.join(sorted(missing))}"
            if decode:
                for ext, payload in members.items():
                    decode_member(ext, payload)
    except (MemberError, ValueError, OSError) as err:
        return count, f"{url}: sample {count}: {err}"
    if count != shard["nsamples"]:
        return count, f"{url}: {count} samples, manifest says {shard['nsamples']}"
    return count, None


def verify(source: str | Dataset, decode: bool = True, progress: bool = False) -> VerifyReport:
    """Check a prepared dataset; problems name the file at fault."""
    dataset = open_dataset(source)
    manifest, manifest_url = dataset.manifest, dataset.url
    report = VerifyReport()
    counts = manifest["counts"]
    if counts["input"] != counts["written"] + counts["quarantined"]:
        report.problems.append(f"{manifest_url}: counts do not add up: input {counts['input']} != "
                               f"written {counts['written']} + quarantined {counts['quarantined']}")
    for name, expected in (("index", counts["written"]), ("quarantine", counts["quarantined"])):
        url = dataset.table_url(name)
        try:
            rows = read_parquet(url).num_rows
        except FileNotFoundError:
            report.problems.append(f"{url}: missing (the manifest counts {expected} rows)")
            continue
        except (OSError, ValueError) as err:
            report.problems.append(f"{url}: not a readable Parquet table ({str(err).splitlines()[0][:120]})")
            continue
        if rows != expected:
            report.problems.append(f"{url}: {rows} rows, manifest counts {expected}")
    per_stage: dict[str, int] = {}
    for shard in tqdm(manifest["shards"], desc="verify", unit="shard", disable=not progress):
        found, problem = check_shard(dataset, shard, decode)
        report.shards += 1
        report.samples += found
        report.bytes += shard["bytes"]
        per_stage[shard["stage"]] = per_stage.get(shard["stage"], 0) + shard["nsamples"]
        if problem:
            report.problems.append(problem)
    for stage, n in per_stage.items():
        if n != counts["written"]:
            report.problems.append(f"{manifest_url}: stage {stage} holds {n} samples, "
                                   f"{counts['written']} were written")
    return report
