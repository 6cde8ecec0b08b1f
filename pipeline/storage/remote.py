"""Fetching shards from any fsspec URL: safety checks, retries, checksums, a bounded cache."""

from __future__ import annotations

import errno
import hashlib
import http.client
import os
import posixpath
import random
import stat
import threading
import time
import urllib.error
import urllib.request
from collections import Counter
from dataclasses import dataclass
from email.utils import parsedate_to_datetime
from pathlib import Path
from urllib.parse import unquote

import fsspec

from pipeline.storage.atomic import atomic_write, write_bytes_atomic
from viewbridge.errors import UserError

PERMANENT = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)  # retrying cannot help
PERMANENT_ERRNO = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.ENAMETOOLONG})
RETRY_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})  # HTTP statuses worth another try


@dataclass(frozen=True)
class NetworkPolicy:
    """Timeouts and retries of every remote read (manifests, tables, shards, source files).

    Environment overrides: ``VIEWBRIDGE_RETRIES`` (attempts), ``VIEWBRIDGE_TIMEOUT`` (seconds a
    connect or a read may wait without a byte: a stalled server is abandoned after that), and
    ``VIEWBRIDGE_RETRY_DELAY`` (the first backoff, doubled each try, with full jitter).
    """

    attempts: int = 5
    timeout: float = 60.0
    base_delay: float = 0.5
    max_delay: float = 30.0  # a longer Retry-After is cut to this

    @classmethod
    def from_env(cls) -> NetworkPolicy:
        env = os.environ
        return cls(attempts=max(1, int(env.get("VIEWBRIDGE_RETRIES", cls.attempts))),
                   timeout=float(env.get("VIEWBRIDGE_TIMEOUT", cls.timeout)),
                   base_delay=float(env.get("VIEWBRIDGE_RETRY_DELAY", cls.base_delay)))

    def delay(self, attempt: int, retry_after: float | None) -> float:
        """Seconds to wait before try ``attempt + 1``: the server's Retry-After, else exponential backoff
        with full jitter."""
        if retry_after is not None:
            return min(max(retry_after, 0.0), self.max_delay)
        return random.uniform(0, min(self.base_delay * 2**attempt, self.max_delay))


class ShortBodyError(ConnectionError):
    """A response body that ended before its Content-Length (a dropped connection)."""


class RemoteReadError(UserError):
    """A read that kept failing (after every retry) or that the server refused for good."""


def _http_status(err: BaseException) -> int | None:
    status = getattr(err, "code", None) if isinstance(err, urllib.error.HTTPError) else getattr(err, "status", None)
    return status if isinstance(status, int) else None


def _retry_after(err: BaseException) -> float | None:
    headers = getattr(err, "headers", None) or {}
    value = headers.get("Retry-After") if hasattr(headers, "get") else None
    if value is None:
        return None
    try:
        return float(value)
    except ValueError:
        try:
            return parsedate_to_datetime(value).timestamp() - time.time()
        except (TypeError, ValueError):
            return None


def _is_transient(err: BaseException) -> bool:
    """Worth another try: a retryable HTTP status, a reset or dropped connection, a short body, a timeout."""
    if isinstance(err, PERMANENT) or (isinstance(err, OSError) and err.errno in PERMANENT_ERRNO):
        return False
    status = _http_status(err)
    if status is not None:
        return status in RETRY_STATUS or status >= 500
    return isinstance(err, (OSError, TimeoutError, ConnectionError, http.client.HTTPException))


def _describe(err: BaseException) -> str:
    status = _http_status(err)
    if status is not None:
        return f"HTTP {status} {getattr(err, 'reason', '') or getattr(err, 'message', '')}".strip()
    text = str(err).splitlines()[0][:200] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def with_retries(fn, what: str, policy: NetworkPolicy | None = None):
    """Call ``fn``, retrying transient failures (429 / 5xx, resets, timeouts, short bodies) with
    exponential backoff and jitter, honouring Retry-After; after the last try, or on a status that
    retrying cannot change, one :class:`RemoteReadError` line naming ``what`` and the status."""
    policy = policy or NetworkPolicy.from_env()
    for attempt in range(policy.attempts):
        try:
            return fn()
        except PERMANENT:
            raise
        except Exception as err:  # noqa: BLE001 - sorted into transient and permanent below
            if not _is_transient(err):
                if _http_status(err) is not None:
                    raise RemoteReadError(f"{what}: {_describe(err)}") from None
                raise
            if attempt == policy.attempts - 1:
                raise RemoteReadError(f"{what}: failed after {policy.attempts} attempts: {_describe(err)}") from None
            time.sleep(policy.delay(attempt, _retry_after(err)))
    raise AssertionError("unreachable")


class UnsafeManifestError(UserError):
    """A manifest names something other than data (a command, a path outside the dataset)."""


class ShardChecksumError(UserError):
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


def read_url(url: str, max_bytes: int | None = None) -> bytes:
    """The bytes at ``url``; with ``max_bytes`` at most that many plus one are read, so a body
    that never ends (an endless device, a lying server) costs bounded memory. Local paths must be
    regular files (a FIFO or a device named like a dataset file would block or never end).
    HTTP(S) is read with the standard library under :class:`NetworkPolicy`'s timeout (a stalled
    body is abandoned, a short one detected); other schemes through fsspec. Both retry."""
    check_regular(url)
    policy = NetworkPolicy.from_env()
    if url.startswith(("http://", "https://")):
        return with_retries(lambda: _read_http(url, max_bytes, policy.timeout), url, policy)

    def once() -> bytes:
        with fsspec.open(url, "rb") as f:
            return _read_bounded(f, max_bytes)

    return with_retries(once, url, policy)


def _read_bounded(f, max_bytes: int | None) -> bytes:
    if max_bytes is None:
        return f.read()
    chunks, size = [], 0
    while size <= max_bytes and (chunk := f.read(min(1 << 22, max_bytes + 1 - size))):
        chunks.append(chunk)
        size += len(chunk)
    return b"".join(chunks)


def _open_http(url: str, timeout: float):
    """One GET's response: 404 / 410 are FileNotFoundError, other error statuses raise HTTPError
    (with the server's headers, for Retry-After)."""
    request = urllib.request.Request(url, headers={"User-Agent": "viewbridge"})
    try:
        return urllib.request.urlopen(request, timeout=timeout)  # noqa: S310 - http(s) only, checked above
    except urllib.error.HTTPError as err:
        err.close()
        if err.code in (404, 410):
            raise FileNotFoundError(f"{url}: HTTP {err.code}") from None
        raise


def _check_length(response, received: int, max_bytes: int | None) -> None:
    """ShortBodyError for a body shorter than its Content-Length (unless cut at ``max_bytes``)."""
    length = response.headers.get("Content-Length")
    if length is not None and length.isdigit() and received < int(length) and (
            max_bytes is None or received <= max_bytes):
        raise ShortBodyError(f"{received} of the {length} bytes its Content-Length announces")


def _read_http(url: str, max_bytes: int | None, timeout: float) -> bytes:
    """One GET's body (see :func:`_open_http`); a body shorter than its Content-Length is ShortBodyError."""
    with _open_http(url, timeout) as response:
        data = _read_bounded(response, max_bytes)
        _check_length(response, len(data), max_bytes)
    return data


def file_digest(path: str | Path, max_bytes: int | None = None) -> tuple[int, str]:
    """(size, sha256) of a local file read in 4 MiB chunks, at most ``max_bytes`` + 1 bytes."""
    digest, size = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while (max_bytes is None or size <= max_bytes) and (chunk := f.read(1 << 22)):
            digest.update(chunk)
            size += len(chunk)
    return size, digest.hexdigest()


def _stream_once(url: str, tmp: Path, nbytes: int, policy: NetworkPolicy) -> tuple[int, str]:
    """Copy at most ``nbytes`` + 1 bytes of ``url`` into ``tmp``, hashing them on the way."""
    http = url.startswith(("http://", "https://"))
    source = _open_http(url, policy.timeout) if http else fsspec.open(url, "rb").open()
    digest, size = hashlib.sha256(), 0
    with source, open(tmp, "wb") as out:
        while size <= nbytes and (chunk := source.read(min(1 << 22, nbytes + 1 - size))):
            digest.update(chunk)
            out.write(chunk)
            size += len(chunk)
        if http:
            _check_length(source, size, nbytes)
    return size, digest.hexdigest()


def download_verified(url: str, dest: Path, sha256: str, nbytes: int) -> None:
    """Stream the shard at ``url`` into ``dest`` (atomically), hashed as it arrives: memory stays a
    few MiB whatever the shard's size. Transient failures retried; one re-fetch on a checksum mismatch."""
    check_regular(url)
    policy = NetworkPolicy.from_env()

    def write(tmp: Path) -> None:
        size, got = with_retries(lambda: _stream_once(url, tmp, nbytes, policy), url, policy)
        if (size, got) != (nbytes, sha256):
            raise ShardChecksumError(_mismatch(url, size, got, nbytes, sha256))

    for attempt in range(2):
        try:
            atomic_write(dest, write)
            return
        except ShardChecksumError:
            if attempt == 1 or is_local(url):
                raise


def _mismatch(url: str, size: int, got: str, nbytes: int, sha256: str) -> str:
    if size > nbytes:
        return f"{url}: more than the {nbytes} bytes the manifest lists; refused after {size} bytes"
    return (f"{url}: corrupted shard: {size} bytes with sha256 {got[:16]}..., "
            f"manifest expects {nbytes} bytes with sha256 {sha256[:16]}...")


class NotRegularFileError(UserError):
    """A local path that is not a regular file (a FIFO, a device, a socket)."""


def check_regular(url: str) -> None:
    """Refuse a local path that exists and is not a regular file (checked before opening it: opening
    a FIFO blocks until a writer appears)."""
    if not is_local(url):
        return
    try:
        mode = os.stat(local_path(url)).st_mode
    except OSError:
        return  # missing: the open reports it as usual
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, "a folder, not a file", url)
    if not stat.S_ISREG(mode):
        raise NotRegularFileError(f"{url}: not a regular file (a FIFO, device or socket); refused")


def is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")


_VERIFIED: dict[str, tuple[int, int, int]] = {}  # cache files hashed in this process -> their signature


def _file_signature(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_size, st.st_ino, st.st_mtime_ns


def _remember(path: Path) -> None:
    _VERIFIED[str(path)] = _file_signature(path)


class ShardCache:
    """Content-addressed local copies of verified shards, evicted oldest-first past a size bound.

    Several threads may fetch at once (the stream opens shards ahead): a copy handed out by :meth:`open`
    is pinned until its file is open, so another fetch's eviction never removes it first; a file that
    another process evicted meanwhile is skipped."""

    def __init__(self, folder: str | Path, max_bytes: int | None = None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._pinned: Counter = Counter()

    def path(self, sha256: str) -> Path:
        return self.folder / f"{sha256}.tar"

    def open(self, url: str, sha256: str, nbytes: int):
        """The verified copy of the shard at ``url``, opened for reading (fetched when absent)."""
        path = self.path(sha256)
        with self._lock:
            self._pinned[path] += 1
        try:
            try:
                return open(self.get(url, sha256, nbytes), "rb")
            except FileNotFoundError:  # another process evicted it between the fetch and the open
                return open(self.get(url, sha256, nbytes), "rb")
        finally:
            with self._lock:
                self._pinned[path] -= 1
                if not self._pinned[path]:
                    del self._pinned[path]
            self.evict()

    def get(self, url: str, sha256: str, nbytes: int) -> Path:
        """The cached copy of the shard at ``url``, fetched and verified when absent. A copy is
        re-hashed on its first use in this process and whenever its size, inode or mtime changed
        since (a copy changed in place, same size, is fetched again, never used)."""
        path = self.path(sha256)
        if path.is_file() and self._intact(path, sha256, nbytes):
            os.utime(path)
            _remember(path)
            return path
        download_verified(url, path, sha256, nbytes)
        _remember(path)
        self.evict(keep=path)
        return path

    @staticmethod
    def _intact(path: Path, sha256: str, nbytes: int) -> bool:
        if _VERIFIED.get(str(path)) == _file_signature(path):
            return True
        return path.stat().st_size == nbytes and file_digest(path, nbytes) == (nbytes, sha256)

    def evict(self, keep: Path | None = None) -> None:
        """Remove the oldest copies until the folder is within ``max_bytes``; never ``keep`` or a
        pinned copy."""
        if self.max_bytes is None:
            return
        with self._lock:
            pinned = set(self._pinned)
        files = []
        for p in self.folder.glob("*.tar"):
            try:
                st = p.stat()
            except FileNotFoundError:  # evicted by another process or thread meanwhile
                continue
            files.append((st.st_mtime, st.st_size, p))
        total = sum(size for _, size, _ in files)
        for _, size, p in sorted(files):
            if total <= self.max_bytes:
                break
            if p != keep and p not in pinned:
                total -= size
                p.unlink(missing_ok=True)


def fetch_verified(url: str, sha256: str, nbytes: int) -> bytes:
    """The shard's bytes, checked against size and sha256 (one re-fetch on mismatch)."""
    for _ in range(2):
        data = read_url(url, max_bytes=nbytes)
        if len(data) == nbytes and hashlib.sha256(data).hexdigest() == sha256:
            return data
        if is_local(url):
            break
    raise ShardChecksumError(_mismatch(url, len(data), hashlib.sha256(data).hexdigest(), nbytes, sha256))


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
        check_regular(url)
        f = open(path, "rb")  # opened before hashing: the bytes read later are the bytes checked
        size, got = file_digest(path, nbytes)
        if (size, got) != (nbytes, sha256) or os.fstat(f.fileno()).st_ino != os.stat(path).st_ino:
            f.close()
            raise ShardChecksumError(_mismatch(url, size, got, nbytes, sha256))
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(stamp, self._signature(path).encode())
        except OSError:
            pass  # a read-only home: verification simply happens again next time
        return f


def read_parquet(url: str, columns: list[str] | None = None, max_bytes: int | None = None):
    """A Parquet table from any fsspec URL, read from memory.

    pyarrow reading through a Python file object can race its I/O threads at interpreter exit
    ("terminate called without an active exception"); an in-memory buffer avoids that.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = read_url(url, max_bytes=max_bytes)
    if max_bytes is not None and len(data) > max_bytes:
        raise RemoteReadError(f"{url}: larger than the {max_bytes} bytes a table may have; refused")
    return pq.read_table(pa.BufferReader(data), columns=columns)
