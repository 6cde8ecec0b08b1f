"""Fetching shards from any fsspec URL: safety checks, retries, checksums, a bounded cache."""

from __future__ import annotations

import hashlib
import os
import posixpath
import time
from pathlib import Path
from urllib.parse import unquote

import fsspec

from pipeline.atomic import write_bytes_atomic
from viewbridge.errors import UserError

TRANSIENT = (OSError, TimeoutError, ConnectionError)
PERMANENT = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)  # retrying cannot help


class UnsafeManifestError(UserError):
    """A manifest names something other than data (a command, a path outside the dataset)."""


class ShardChecksumError(IOError):
    """A shard's bytes do not match its manifest entry."""


def decoded_forms(url: str) -> list[str]:
    """``url`` and what it becomes after each round of percent-decoding (a client or server may
    decode once or twice), with backslashes read as separators."""
    forms = [url]
    for _ in range(3):
        nxt = unquote(forms[-1])
        if nxt == forms[-1]:
            break
        forms.append(nxt)
    return [f.replace("\\", "/") for f in forms]


def check_relative_url(url: str, manifest_url: str) -> None:
    """Refuse `pipe:` URLs, absolute paths, other schemes and `..` escapes in a manifest, in the
    URL as written and in every percent-decoded, normalised form of it (any scheme)."""
    for form in decoded_forms(url):
        if form.startswith("pipe:"):
            raise UnsafeManifestError(f"{manifest_url}: shard URL {url!r} is a shell command (pipe:); "
                                      "refused (pass allow_unsafe=True to run it)")
        if "://" in form or form.startswith("/") or form.startswith("~") or "\0" in form or ":" in form.split("/")[0]:
            raise UnsafeManifestError(f"{manifest_url}: shard URL {url!r} is not relative to the "
                                      "manifest; refused (pass allow_unsafe=True to follow it)")
        if ".." in form.split("/") or posixpath.normpath(form).split("/")[0] == "..":
            raise UnsafeManifestError(f"{manifest_url}: shard URL {url!r} escapes the dataset folder "
                                      "with '..'; refused (pass allow_unsafe=True to follow it)")


def check_inside(url: str, manifest_url: str) -> None:
    """A local shard must resolve (symlinks followed) inside the manifest's folder."""
    if not (is_local(url) and is_local(manifest_url)):
        return
    root = os.path.realpath(os.path.dirname(local_path(manifest_url)) or ".")
    target = os.path.realpath(local_path(url))
    if os.path.commonpath([root, target]) != root:
        raise UnsafeManifestError(f"{manifest_url}: shard {url!r} resolves to {target}, outside the dataset "
                                  f"folder {root} (a symlink out of it); refused")


def with_retries(fn, what: str, attempts: int = 4, base_delay: float = 0.2):
    """Call ``fn`` retrying transient I/O errors with exponential backoff."""
    for attempt in range(attempts):
        try:
            return fn()
        except PERMANENT:
            raise
        except TRANSIENT as err:
            if attempt == attempts - 1:
                raise OSError(f"{what}: failed after {attempts} attempts: {err}") from err
            time.sleep(base_delay * 2**attempt)
    raise AssertionError("unreachable")


def read_url(url: str, max_bytes: int | None = None) -> bytes:
    """The bytes at ``url``; with ``max_bytes`` at most that many plus one are read, so a body
    that never ends (an endless device, a lying server) costs bounded memory."""
    # HTTP bodies are streamed (block_size=0): a ranged read fails on servers without Range support
    # (python -m http.server), and one stream beats many 4 MB range requests for a shard
    options = {"block_size": 0} if url.startswith(("http://", "https://")) else {}

    def once() -> bytes:
        with fsspec.open(url, "rb", **options) as f:
            if max_bytes is None:
                return f.read()
            chunks, size = [], 0
            while size <= max_bytes and (chunk := f.read(min(1 << 22, max_bytes + 1 - size))):
                chunks.append(chunk)
                size += len(chunk)
            return b"".join(chunks)

    return with_retries(once, url)


def is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")


class ShardCache:
    """Content-addressed local copies of verified shards, evicted oldest-first past a size bound."""

    def __init__(self, folder: str | Path, max_bytes: int | None = None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes

    def path(self, sha256: str) -> Path:
        return self.folder / f"{sha256}.tar"

    def get(self, url: str, sha256: str, nbytes: int) -> Path:
        path = self.path(sha256)
        if path.is_file() and path.stat().st_size == nbytes:
            os.utime(path)
            return path
        data = fetch_verified(url, sha256, nbytes)
        write_bytes_atomic(path, data)
        self.evict(keep=path)
        return path

    def evict(self, keep: Path) -> None:
        if self.max_bytes is None:
            return
        files = sorted(self.folder.glob("*.tar"), key=lambda p: p.stat().st_mtime)
        total = sum(p.stat().st_size for p in files)
        for p in files:
            if total <= self.max_bytes:
                break
            if p != keep:
                total -= p.stat().st_size
                p.unlink(missing_ok=True)


def fetch_verified(url: str, sha256: str, nbytes: int) -> bytes:
    """The shard's bytes, checked against size and sha256 (one re-fetch on mismatch)."""
    for _ in range(2):
        data = read_url(url, max_bytes=nbytes)
        if len(data) == nbytes and hashlib.sha256(data).hexdigest() == sha256:
            return data
        if is_local(url):
            break
    got = hashlib.sha256(data).hexdigest()
    if len(data) > nbytes:
        raise ShardChecksumError(f"{url}: more than the {nbytes} bytes the manifest lists; refused after "
                                 f"{len(data)} bytes")
    raise ShardChecksumError(f"{url}: corrupted shard: {len(data)} bytes with sha256 {got[:16]}..., "
                             f"manifest expects {nbytes} bytes with sha256 {sha256[:16]}...")


def default_stamp_dir() -> Path:
    return Path(os.environ.get("VIEWBRIDGE_CACHE", Path.home() / ".cache" / "viewbridge")) / "verified"


def local_path(url: str) -> str:
    return url[len("file://"):] if url.startswith("file://") else url


class LocalVerifier:
    """Verify a local shard's sha256 once, then trust it while its size and mtime are unchanged.

    Stamps live in ``folder`` (default ``$VIEWBRIDGE_CACHE/verified``); with ``always`` every open
    re-hashes. Writing a shard changes its mtime, so a modified file is always re-checked.
    """

    def __init__(self, folder: Path | None = None, always: bool = False):
        self.folder, self.always = folder or default_stamp_dir(), always

    def _stamp(self, sha256: str) -> Path:
        return self.folder / f"{sha256}.stamp"

    def _signature(self, path: str) -> str:
        st = os.stat(path)
        return f"{os.path.realpath(path)}\n{st.st_size}\n{st.st_mtime_ns}"

    def open(self, url: str, sha256: str, nbytes: int):
        path = local_path(url)
        stamp = self._stamp(sha256)
        if not self.always and stamp.is_file() and stamp.read_text() == self._signature(path):
            return open(path, "rb")
        data = fetch_verified(url, sha256, nbytes)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(stamp, self._signature(path).encode())
        except OSError:
            pass  # a read-only home: verification simply happens again next time
        import io

        return io.BytesIO(data)


def read_parquet(url: str, columns: list[str] | None = None):
    """A Parquet table from any fsspec URL, read from memory.

    pyarrow reading through a Python file object can race its I/O threads at interpreter exit
    ("terminate called without an active exception"); an in-memory buffer avoids that.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pq.read_table(pa.BufferReader(read_url(url)), columns=columns)
