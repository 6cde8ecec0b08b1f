"""Reading shards: each opened once, its tar headers indexed, members read by offset. Local shards
are verified and stamped, remote ones streamed into the shard cache while hashed, and the next
shards opened ahead in threads."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

from pipeline.storage.remote import LocalVerifier, ShardCache, check_inside, default_stamp_dir, is_local
from pipeline.storage.shards import index_samples, read_spans
from pipeline.stream.options import ShardRef, StreamConfig, StreamError

DEFAULT_CACHE_BYTES = 16 << 30  # remote shards cached without a cache_dir of the user's: $VIEWBRIDGE_CACHE/shards


class ShardOpener:
    """Local shards: verified once (hashed in chunks, never read whole into memory) and trusted while
    unchanged (``verify="always"`` re-hashes every open). Remote shards: streamed into the shard
    cache while hashed (``cache_dir``, else ``$VIEWBRIDGE_CACHE/shards`` bounded at 16 GiB), then
    read from there like local ones."""

    def __init__(self, config: StreamConfig):
        folder = config.cache_dir or default_stamp_dir().parent / "shards"
        limit = config.cache_bytes if config.cache_dir else (config.cache_bytes or DEFAULT_CACHE_BYTES)
        self.cache = ShardCache(folder, limit)
        self.local = LocalVerifier(always=config.verify == "always")
        self.manifest_url, self.allow_unsafe = config.manifest_url, config.allow_unsafe

    def open(self, url: str, sha256: str, nbytes: int):
        if is_local(url):
            if not self.allow_unsafe:
                check_inside(url, self.manifest_url)
            return self.local.open(url, sha256, nbytes)
        return self.cache.open(url, sha256, nbytes)


class OpenShards:
    """The shards one worker reads, in the order it first needs them: each opened (fetched and
    verified), and its tar headers indexed, up to ``ahead`` shards in advance, concurrently in
    ``ahead`` threads; the last two used stay open (a shuffle window can straddle a shard boundary)."""

    def __init__(self, opener: ShardOpener, wanted: dict[str, set[str]], refs: list[ShardRef], ahead: int = 2):
        self.opener, self.wanted, self.refs, self.ahead = opener, wanted, refs, max(ahead, 1)
        self.pool = ThreadPoolExecutor(self.ahead)  # the shards ahead are fetched concurrently
        self.pending: dict[str, Future] = {}
        self.open: dict[str, dict] = {}
        self.next = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.pool.shutdown(wait=True, cancel_futures=True)
        loaded = [f.result() for f in self.pending.values() if not f.cancelled() and f.exception() is None]
        for shard in [*self.open.values(), *loaded]:
            for f in shard["files"]:
                f.close()

    def _load(self, ref: ShardRef) -> dict:
        """Every part of every wanted stage opened and indexed: samples as (key, {stage: (file, spans)})."""
        files, index = [], {}
        for stage, exts in self.wanted.items():
            index[stage] = []
            for part in ref.urls[stage]:
                files.append(self.opener.open(*part))
                index[stage] += [(key, (files[-1], part[0], spans))
                                 for key, spans in index_samples(files[-1], part[0], select=exts.__contains__)]
        by_key = {stage: dict(entries) for stage, entries in index.items() if stage != "images"}
        samples = []
        for key, where in index["images"]:
            parts = {stage: keyed.get(key) for stage, keyed in by_key.items()}
            if key in ref.skip_keys or (ref.keep_keys is not None and key not in ref.keep_keys):
                continue
            if any(v is None for v in parts.values()):
                raise StreamError(f"{ref.name}: sample {key} is missing from a stage's shard "
                                  "but not listed in its missing_keys")
            samples.append((key, {"images": where, **parts}))
        if len(samples) != ref.count:
            raise StreamError(f"{ref.name}: {len(samples)} complete samples, the manifest lists {ref.count}")
        return {"files": files, "samples": samples}

    def _get(self, ref: ShardRef) -> dict:
        if ref.name in self.open:
            self.open[ref.name] = self.open.pop(ref.name)  # most recently used last
            return self.open[ref.name]
        if ref.name not in self.pending:  # needed again after it was closed (a wrap-around, a window)
            self.pending[ref.name] = self.pool.submit(self._load, ref)
        while self.next < len(self.refs) and len(self.pending) <= self.ahead:
            upcoming = self.refs[self.next]
            if upcoming.name not in self.open and upcoming.name not in self.pending:
                self.pending[upcoming.name] = self.pool.submit(self._load, upcoming)
            self.next += 1
        self.open[ref.name] = self.pending.pop(ref.name).result()
        while len(self.open) > 2:
            for f in self.open.pop(next(iter(self.open)))["files"]:
                f.close()
        return self.open[ref.name]

    def sample(self, ref: ShardRef, index: int, is_pad: bool) -> dict:
        """Sample ``index`` of shard ``ref`` (its members' bytes), as the decoders take it."""
        shard = self._get(ref)
        key, where = shard["samples"][index]
        members: dict[str, bytes] = {}
        for f, url, spans in where.values():
            members.update(read_spans(f, spans, url))
        return {"key": key, "members": members, "is_pad": is_pad}
