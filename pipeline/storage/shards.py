"""Shard files: deterministic tar writing under a temporary name, atomic rename, reading back.

Tars are byte-identical for the same members: fixed mtime, owner and mode, members in the order
given (samples sorted by key, members in a fixed order within a sample).
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from pipeline.storage.atomic import atomic_write, write_bytes_atomic
from viewbridge.errors import UserError

TAR_MTIME = 0
TAR_HEADER = 512  # bytes of one tar member header; each member is padded to a multiple of 512


def tar_bytes(member_sizes: list[int]) -> int:
    """Bytes the members of these sizes take in a tar (headers and padding, no end blocks)."""
    return sum(TAR_HEADER + -(-n // 512) * 512 for n in member_sizes)


def npy_file_bytes(shape: tuple[int, ...], itemsize: int) -> int:
    """Bytes of a .npy file of this shape (the format's 128-byte header for small shapes)."""
    n = itemsize
    for d in shape:
        n *= d
    return 128 + n


class _HashingWriter(io.RawIOBase):
    """A write-only file that hashes and counts what passes through it."""

    def __init__(self, f):
        self.f, self.sha, self.size = f, hashlib.sha256(), 0

    def writable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.size

    def write(self, data) -> int:
        self.sha.update(data)
        self.size += len(data)
        return self.f.write(data)


def write_tar(path: Path, members: Iterable[tuple[str, bytes]]) -> tuple[int, str]:
    """Write members to ``path`` atomically; returns (bytes, sha256)."""
    written = {}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as raw:
            hw = written["hw"] = _HashingWriter(raw)
            with tarfile.open(fileobj=hw, mode="w", format=tarfile.GNU_FORMAT) as tar:
                for name, data in members:
                    info = tarfile.TarInfo(name)
                    info.size, info.mtime, info.mode = len(data), TAR_MTIME, 0o444
                    info.uid = info.gid = 0
                    info.uname = info.gname = ""
                    tar.addfile(info, io.BytesIO(data))

    atomic_write(path, write, fsync=True)
    return written["hw"].size, written["hw"].sha.hexdigest()


def part_url(base_url: str, part: int) -> str:
    """Part 0 of a shard keeps the shard's name (``<name>.tar``); part k is ``<name>-p<k:03d>.tar``."""
    return base_url if part == 0 else f"{base_url.removesuffix('.tar')}-p{part:03d}.tar"


class PartWriter:
    """A shard's samples written as tar parts of at most ``max_bytes`` each (a sample is never split,
    so a part holds at least one). Each part is written, renamed and hashed as soon as it is full, so
    a task holds one part's members at a time."""

    def __init__(self, out_dir: Path, base_url: str, max_bytes: int):
        self.out_dir, self.base_url, self.max_bytes = out_dir, base_url, max_bytes
        self.parts: list[dict] = []
        self.members: list[tuple[str, bytes]] = []
        self.bytes = self.samples = 0

    def place(self, sample_bytes: int) -> str:
        """The URL of the part the next sample (of about ``sample_bytes`` in the tar) goes into."""
        if self.samples and self.bytes + sample_bytes > self.max_bytes:
            self._flush()
        return part_url(self.base_url, len(self.parts))

    def add(self, members: list[tuple[str, bytes]]) -> None:
        """One sample's members, into the part :meth:`place` named."""
        self.members += members
        self.bytes += tar_bytes([len(d) for _, d in members])
        self.samples += 1

    def _flush(self) -> None:
        url = part_url(self.base_url, len(self.parts))
        size, sha = write_tar(self.out_dir / url, self.members)
        self.parts.append({"url": url, "nsamples": self.samples, "bytes": size, "sha256": sha})
        self.members, self.bytes, self.samples = [], 0, 0

    def close(self) -> dict:
        """The marker fields of the written parts: ``parts``, ``shard`` (part 0's URL, None when no
        sample was written), ``bytes`` (all parts) and ``sha256`` (part 0's when it is the only one,
        else the sha256 of the parts' digests joined by commas)."""
        if self.samples:
            self._flush()
        shas = [part["sha256"] for part in self.parts]
        digest = shas[0] if len(shas) == 1 else (hashlib.sha256(",".join(shas).encode()).hexdigest() if shas else None)
        return {"parts": self.parts, "shard": self.parts[0]["url"] if self.parts else None,
                "bytes": sum(part["bytes"] for part in self.parts), "sha256": digest}


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON under a temporary name and rename it into place."""
    write_bytes_atomic(path, json.dumps(obj, indent=1, sort_keys=True).encode())


def read_json_object(path: Path) -> dict | None:
    """A JSON object from ``path``, or None when the file is missing, unreadable or not an object."""
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return obj if isinstance(obj, dict) else None


class DuplicateMemberError(UserError):
    """A tar that holds one sample's member twice."""


def split_member(name: str) -> tuple[str, str]:
    """('key', 'ext') of a member name; the key is everything before the first dot."""
    key, _, ext = name.partition(".")
    return key, ext


def _selected_members(fileobj, url: str, select) -> Iterator[tuple[tarfile.TarFile, str, str, tarfile.TarInfo]]:
    """(tar, key, ext, member) of every regular member ``select(ext)`` keeps, in file order, from the
    headers (bodies are skipped with a seek); a file that is not a tar is a ReadError naming ``url``."""
    try:
        tar = tarfile.open(fileobj=fileobj, mode="r:")
    except tarfile.TarError as err:
        raise tarfile.ReadError(f"{url or 'tar'}: not a readable tar ({err})") from None
    with tar:
        for info in tar:
            if not info.isreg():
                continue
            key, ext = split_member(info.name)
            if select is None or select(ext):
                yield tar, key, ext, info


def _check_first(ext: str, sample: dict, info: tarfile.TarInfo, url: str) -> None:
    if ext in sample:
        raise DuplicateMemberError(f"{url or 'tar'}: member {info.name!r} appears twice (webdataset "
                                   "refuses such a tar: which copy a reader keeps is undefined)")


def iter_samples(fileobj, url: str = "", select=None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Group a tar's members into (key, {ext: bytes}), in file order, as webdataset groups them.

    The tar is read in seekable mode: each kept member's body is one read call, and members that
    ``select(ext)`` rejects are skipped with a seek. (webdataset's streaming reader assembles every
    body from 512-byte blocks and joins them: a third of the stream's time for 10 MB feature
    members; BENCHMARKS.md.) Only regular files are members; ``url`` names the tar in errors.
    """
    key, sample = None, {}
    for tar, k, ext, info in _selected_members(fileobj, url, select):
        if k != key:
            if sample:
                yield key, sample
            key, sample = k, {}
        _check_first(ext, sample, info, url)
        sample[ext] = tar.extractfile(info).read()  # ReadError when the member runs past the end
    if sample:
        yield key, sample


def index_samples(fileobj, url: str = "", select=None) -> list[tuple[str, dict[str, tuple[int, int]]]]:
    """(key, {ext: (offset, size)}) of a seekable tar's samples, in file order, from its headers only
    (bodies are skipped with a seek), so a reader holds one sample at a time (:func:`read_spans`).
    Same grouping and checks as :func:`iter_samples`."""
    samples: list[tuple[str, dict[str, tuple[int, int]]]] = []
    for _, k, ext, info in _selected_members(fileobj, url, select):
        if not samples or samples[-1][0] != k:
            samples.append((k, {}))
        _check_first(ext, samples[-1][1], info, url)
        samples[-1][1][ext] = (info.offset_data, info.size)
    return samples


def read_spans(fileobj, spans: dict[str, tuple[int, int]], url: str = "") -> dict[str, bytes]:
    """The members at ``spans`` (from :func:`index_samples`); a body cut short is a ReadError."""
    out = {}
    for ext, (offset, size) in spans.items():
        fileobj.seek(offset)
        data = fileobj.read(size)
        if len(data) != size:
            raise tarfile.ReadError(f"{url or 'tar'}: member .{ext} runs past the end of the file")
        out[ext] = data
    return out
