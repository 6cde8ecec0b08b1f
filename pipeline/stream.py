"""Streaming loaders: a manifest URL and a split name -> batches of tensors for the model.

Every sample of the split is seen exactly once per epoch across all ranks and workers, in one
global order per (seed, epoch) that ranks take round-robin by batch (pipeline/stream_order.py:
padding, dropping, elastic resumption, worker independence). A worker reads one sample at a time
from its shards (a tar's headers indexed once, members read by offset), with the next shards
opened, fetched and verified ahead in a thread. Resuming from ``state_dict()`` starts at the first
global batch not yet delivered, without decoding what was already consumed.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from pipeline.buffer_pool import BufferPool
from pipeline.dataset import Dataset
from pipeline.manifest import load_manifest, shard_url
from pipeline.members import MemberError, decode_image_into, decode_member, image_shape
from pipeline.model_stages import stream_fields
from pipeline.remote import LocalVerifier, ShardCache, check_inside, check_relative_url, default_stamp_dir, is_local
from pipeline.shards import index_samples, read_spans
from pipeline.stages.features import decode_tokens
from pipeline.stream_order import EpochOrder, batch_ids, shard_order
from viewbridge import geometry
from viewbridge.errors import UserError

# Stream field -> the tar member extensions that can hold it: the images stage's, then every model stage's.
IMAGE_MEMBERS = {"pano": ("pano.jpg",), "sat": ("sat.png", "sat.jpg"), "meta": ("json",)}


def field_members() -> dict[str, tuple[str, ...]]:
    """Stream field -> the member extensions that can hold it: the images stage's, then every
    registered model stage's (read when a stream opens, so a stage registered later is known)."""
    return {**IMAGE_MEMBERS, **{f: (spec.member,) for f, spec in stream_fields().items()}}
IMAGE_FIELDS = ("pano", "sat")  # decoded straight into the batch's uint8 buffers
ORIENTATIONS = ("known", "unknown")


class StreamError(UserError):
    pass


@dataclass(frozen=True)
class StreamConfig:
    manifest_url: str
    split: str
    fields: tuple[str, ...] = ("pano", "sat", "meta")
    batch_size: int = 24
    shuffle: bool = True
    seed: int = 0
    orientation: str = "known"  # known | unknown | a limit in degrees such as "20" (+-20 deg)
    even: str = "pad"  # pad | drop
    shuffle_buffer: int = 256  # the shuffle window: positions are permuted within windows of this many samples
    prefetch_shards: int = 2  # shards each worker opens (fetches, verifies, indexes) ahead of the one it reads
    cache_dir: str | None = None
    cache_bytes: int | None = None
    allow_unsafe: bool = False
    decode_threads: int = 1  # decode a batch's samples in threads (OpenCV releases the GIL)
    verify: str = "once"  # local shards: "once" (re-hash only when changed) | "always"
    headings: str = "random"  # random: drawn per (seed, epoch, key) | frozen: frozen_heading_change(key, orientation)
    dequantize: str = "cpu"  # int8 tokens: cpu (float16 batches) | device (int8 + <field>_scale; viewbridge.batch)
    cities: tuple[str, ...] | None = None  # only the split's samples of these cities
    keys: tuple[str, ...] | None = None  # only these samples of the split (each must be in it)
    manifest: dict | None = field(default=None, compare=False, repr=False)  # already loaded (pipeline.dataset)

    def __post_init__(self):
        """Refuse argument values the stream cannot honour, saying what is allowed."""
        checks = (
            (_positive_int(self.batch_size), f"batch_size={self.batch_size!r}: expected an integer >= 1"),
            (_positive_int(self.decode_threads), f"decode_threads={self.decode_threads!r}: expected an integer >= 1"),
            (_positive_int(self.shuffle_buffer), f"shuffle_buffer={self.shuffle_buffer!r}: expected an integer >= 1"),
            (_positive_int(self.prefetch_shards), f"prefetch_shards={self.prefetch_shards!r}: expected an int >= 1"),
            (self.verify in ("once", "always"), f"verify={self.verify!r}: expected 'once' or 'always'"),
            (self.even in ("pad", "drop"), f"even={self.even!r}: expected 'pad' or 'drop'"),
            (self.headings in ("random", "frozen"), f"headings={self.headings!r}: expected 'random' or 'frozen'"),
            (self.dequantize in ("cpu", "device"), f"dequantize={self.dequantize!r}: expected 'cpu' or 'device'"),
        )
        for ok, message in checks:
            if not ok:
                raise StreamError(message)
        yaw_limit(self.orientation)


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


@dataclass
class ShardRef:
    name: str
    count: int  # samples complete in every requested stage
    urls: dict[str, list[tuple[str, str, int]]]  # stage -> (url, sha256, bytes) of each tar part, in order
    skip_keys: frozenset = field(default_factory=frozenset)
    keep_keys: frozenset | None = None  # a filtered stream: only these keys of the shard


def yaw_limit(orientation: str) -> float:
    """Maximum |yaw change| in degrees for an orientation setting (0: known, 180: unknown)."""
    if orientation == "known":
        return 0.0
    if orientation == "unknown":
        return 180.0
    try:
        limit = float(orientation)
    except ValueError:
        limit = math.nan
    if not 0 < limit <= 180:  # also refuses nan and inf
        raise StreamError(f"orientation {orientation!r}: expected known, unknown or a limit in "
                          "degrees in (0, 180] such as 20 or 30")
    return limit


def frozen_heading_change(key: str, orientation: str) -> float:
    """The frozen test-time heading change (degrees) of sample ``key`` under a protocol.

    Every run and every user gets the same value: ``u`` is the first 8 bytes of
    ``sha256("<orientation>:<key>")`` as a fraction of 2**64, and the change is uniform in
    ``[-limit, limit)``: +-180 deg for ``unknown``, +-20 / +-30 deg for ``20`` / ``30``.
    """
    limit = yaw_limit(orientation)
    digest = hashlib.sha256(f"{orientation}:{key}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    return (2 * u - 1) * limit


def resolve(config: StreamConfig) -> tuple[dict, list[ShardRef], dict[str, str]]:
    """(manifest, shards of the split in manifest order, field -> member extension)."""
    manifest = config.manifest or load_manifest(config.manifest_url, allow_unsafe=config.allow_unsafe)
    if config.split != "all" and config.split not in manifest["splits"]:
        raise StreamError(f"{config.manifest_url}: no split {config.split!r}; "
                          f"available: all, {', '.join(sorted(manifest['splits']))}")
    yaw_limit(config.orientation)
    members, known = {}, field_members()
    for f in config.fields:
        if f not in known:
            raise StreamError(f"unknown field {f!r}; known: {', '.join(known)}")
        ext = next((e for e in known[f] if e in manifest["fields"]), None)
        if ext is None:
            raise StreamError(f"{config.manifest_url}: field {f!r} is not in this dataset (it has "
                              f"{', '.join(sorted(manifest['fields']))}); run its prepare stage first")
        members[f] = ext
    members.setdefault("meta", "json")
    stages = {manifest["fields"][ext]["stage"] for ext in members.values()}
    groups = ({s["group"] for s in manifest["shards"]} if config.split == "all"
              else set(manifest["splits"][config.split]))
    by_name: dict[str, dict[str, list[dict]]] = {}
    for entry in manifest["shards"]:
        if entry["group"] in groups:
            by_name.setdefault(entry["name"], {}).setdefault(entry["stage"], []).append(entry)
    refs = []
    for name, entries in by_name.items():
        missing_stage = stages - set(entries)
        if missing_stage:
            raise StreamError(f"{config.manifest_url}: shard {name} has no {sorted(missing_stage)} stage")
        urls, skip = {}, set()
        for stage in stages:
            parts = sorted(entries[stage], key=lambda e: e.get("part", 0))
            if not config.allow_unsafe:
                for e in parts:
                    check_relative_url(e["url"], config.manifest_url)
            urls[stage] = [(shard_url(config.manifest_url, e["url"]), e["sha256"], e["bytes"]) for e in parts]
            skip |= {k for e in parts for k in e.get("missing_keys", [])}
        count = sum(e["nsamples"] for e in entries["images"]) - len(skip)
        refs.append(ShardRef(name, count, urls, frozenset(skip)))
    if config.cities is not None or config.keys is not None:
        refs = filtered(config, manifest, refs)
    return manifest, refs, members


def filtered(config: StreamConfig, manifest: dict, refs: list[ShardRef]) -> list[ShardRef]:
    """The split's shards narrowed to ``config.cities`` and ``config.keys`` (from the index): each
    kept shard lists its kept keys and counts them, so the order stays exact and resumable. A city
    or key that the split does not hold is refused."""
    index = Dataset(config.manifest_url, manifest).table("index", columns=["key", "shard", "city"]).to_pylist()
    name_of = {e["url"]: e["name"] for e in manifest["shards"] if e["stage"] == "images"}
    split = {ref.name for ref in refs}
    rows = [r for r in index if name_of.get(r["shard"]) in split]
    where = f"{config.manifest_url}: split {config.split!r}"
    if config.cities is not None:
        present = sorted({r["city"] for r in rows})
        unknown = sorted(set(config.cities) - set(present))
        if unknown:
            raise StreamError(f"{where} has no samples of {', '.join(unknown)}; its cities: {', '.join(present)}")
        rows = [r for r in rows if r["city"] in config.cities]
    if config.keys is not None:
        wanted = set(config.keys)
        missing = sorted(wanted - {r["key"] for r in rows})
        if missing:
            raise StreamError(f"{where}: {len(missing)} of the {len(wanted)} keys are not among its samples"
                              f"{' of ' + ', '.join(config.cities) if config.cities else ''} (first: "
                              f"{', '.join(missing[:3])})")
        rows = [r for r in rows if r["key"] in wanted]
    kept: dict[str, set[str]] = {}
    for r in rows:
        kept.setdefault(name_of[r["shard"]], set()).add(r["key"])
    out = []
    for ref in refs:
        keys = frozenset(kept.get(ref.name, set()) - ref.skip_keys)
        if keys:
            out.append(ShardRef(ref.name, len(keys), ref.urls, ref.skip_keys, keys))
    return out


def dist_info(rank: int | None, world: int | None) -> tuple[int, int]:
    """Rank and world size from arguments, torch.distributed, or RANK/WORLD_SIZE."""
    if rank is None or world is None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        else:
            rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if not _positive_int(world) or not (isinstance(rank, int) and not isinstance(rank, bool) and 0 <= rank < world):
        raise StreamError(f"rank={rank!r}, world_size={world!r}: expected integers with 0 <= rank < world_size")
    return rank, world


DEFAULT_CACHE_BYTES = 16 << 30  # remote shards cached without a cache_dir of the user's: $VIEWBRIDGE_CACHE/shards


class _Opener:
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

    def __init__(self, opener: _Opener, wanted: dict[str, set[str]], refs: list[ShardRef], ahead: int = 2):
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



class ShardStream(IterableDataset):
    """One rank's share of a split: an IterableDataset of ready batches, usable in any DataLoader.

    ``DataLoader(stream, batch_size=None, num_workers=W, pin_memory=..., persistent_workers=...)``
    yields every sample of the rank exactly once for any ``W`` (batches split by ``get_worker_info``),
    in the same order (pipeline/stream_order.py). ``start`` is the first global batch (a resume)."""

    def __init__(self, config: StreamConfig, epoch: int = 0, rank: int | None = None, world: int | None = None,
                 start: int = 0, resolved: tuple | None = None):
        super().__init__()
        self.config, self.epoch, self.start = config, epoch, start
        self.rank, self.world = dist_info(rank, world)
        self.manifest, self.refs, self.members = resolved or resolve(config)

    @property
    def total(self) -> int:
        return sum(r.count for r in self.refs)

    def order(self) -> EpochOrder:
        c = self.config
        self._shards = [self.refs[i] for i in shard_order(len(self.refs), c.shuffle, c.seed, self.epoch)]
        return EpochOrder([r.count for r in self._shards], c.batch_size, c.shuffle_buffer, c.shuffle, c.seed,
                          self.epoch)

    def batch_ids(self) -> list[int]:
        """The global batches this rank delivers, in order."""
        return batch_ids(self.total, self.config.batch_size, self.start, self.rank, self.world, self.config.even)

    def __len__(self) -> int:
        return len(self.batch_ids())

    def _wanted(self) -> dict[str, set[str]]:
        """{stage: member extensions} to read."""
        wanted: dict[str, set[str]] = {}
        for field_name, ext in self.members.items():
            stage = self.manifest["fields"][ext]["stage"]
            wanted.setdefault(stage, set()).add(ext)
            if f"{field_name}.scale.npy" in self.manifest["fields"]:
                wanted[stage].add(f"{field_name}.scale.npy")
        return wanted

    def _undecoded(self, ids: list[int]) -> Iterator[list[dict]]:
        """Batches of undecoded samples (members read one sample at a time), the shards they need
        opened (fetched, verified, indexed) ahead in a thread while the current ones are read."""
        order = self.order()
        plans = [order.batch(g) for g in ids]
        needed = list(dict.fromkeys(shard for plan in plans for shard, _, _ in plan))
        shards = OpenShards(_Opener(self.config), self._wanted(), [self._shards[i] for i in needed],
                            ahead=self.config.prefetch_shards)
        with shards:
            for plan in plans:
                yield [shards.sample(self._shards[shard], index, is_pad) for shard, index, is_pad in plan]

    def __iter__(self):
        info = get_worker_info()
        ids = self.batch_ids()
        if info is not None:
            ids = ids[info.id::info.num_workers]
        batches = self._undecoded(ids)
        pool = None if info else BufferPool()  # workers hand batches over in fresh shared memory
        if self.config.decode_threads > 1:
            yield from self._decoded_in_threads(batches, pool)
        else:
            for batch in batches:
                images, jobs = self._decode_jobs(batch, pool)
                yield collate([decode_sample(*job) for job in jobs], pool, images)

    def _decode_jobs(self, batch: list[dict], pool: BufferPool | None) -> tuple[dict, list[tuple]]:
        """The batch's image buffers, and the ``decode_sample`` arguments of each of its samples."""
        images = image_buffers(batch, self.members, pool)
        return images, [(item, self.members, self.config, self.epoch, slots(images, k))
                        for k, item in enumerate(batch)]

    def _decoded_in_threads(self, batches: Iterator[list[dict]], pool: BufferPool | None,
                            depth: int = 2) -> Iterator[dict]:
        """Decode samples in a thread pool and collate each batch in its own thread, ``depth``
        batches in flight: reading, decoding and collating overlap (the decoders and numpy's
        copies release the GIL), and batches come out in order."""
        def collated(futures, images):
            return collate([f.result() for f in futures], pool, images)

        with ThreadPoolExecutor(self.config.decode_threads) as decoders, ThreadPoolExecutor(1) as collator:
            pending: deque = deque()
            for batch in batches:
                images, jobs = self._decode_jobs(batch, pool)
                futures = [decoders.submit(decode_sample, *job) for job in jobs]
                pending.append(collator.submit(collated, futures, images))
                if len(pending) >= depth:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()


def decode_sample(item: dict, members: dict[str, str], config: StreamConfig, epoch: int,
                  image_slots: dict[str, np.ndarray]) -> dict:
    """Decode the requested members (images into their slots of the batch's buffers), apply the
    yaw augmentation, attach the heading."""
    raw = item["members"]
    meta = decode_member("json", raw["json"])
    out = {"key": item["key"], "is_pad": item["is_pad"], "meta": meta}
    for f, ext in members.items():
        if f in image_slots:
            try:
                out[f] = decode_image_into(ext, raw[ext], image_slots[f])
            except MemberError as e:
                raise StreamError(f"sample {item['key']}: {e}") from None
        elif f != "meta":
            out[f] = decode_member(ext, raw[ext], rgb=True)
            scale = f"{f}.scale.npy"
            if scale in raw and config.dequantize == "device":  # int8 + scales travel; the model's device multiplies
                out[f"{f}_scale"] = decode_member(scale, raw[scale])
            elif scale in raw:
                out[f] = decode_tokens(out[f], decode_member(scale, raw[scale])).astype(np.float16)
    yaw = float(meta["yaw"])
    if yaw_limit(config.orientation) > 0:
        yaw = roll_views(out, meta, config, epoch)
    out["yaw"] = yaw
    return out


def roll_columns(key: str, config: StreamConfig, epoch: int, units: int) -> int:
    """Columns (of ``units`` per turn) to roll sample ``key`` by: a frozen test heading, or a
    random one drawn from (seed, epoch, key)."""
    limit = yaw_limit(config.orientation)
    if config.headings == "frozen":
        return int(round(-frozen_heading_change(key, config.orientation) / 360 * units))
    rng = np.random.default_rng([config.seed, epoch, int.from_bytes(key.encode()[:16].ljust(16, b"\0"), "big") % 2**63])
    if limit >= 180:
        return int(rng.integers(units))
    return int(round(-rng.uniform(-limit, limit) / 360 * units))


def roll_views(sample: dict, meta: dict, config: StreamConfig, epoch: int) -> float:
    """Roll the panorama and/or its token columns by one heading change; returns the new yaw.

    With cached features the heading is quantised to whole token columns (360 / w_tok degrees) and
    the tokens are those of the unrolled image (an approximation); a panorama alone rolls by pixels.
    """
    width = meta["pano_width"]
    units = sample["grd_dino"].shape[1] if "grd_dino" in sample else width
    shift = roll_columns(sample["key"], config, epoch, units)
    for f in ("grd_dino", "grd_dino_scale"):
        if f in sample:
            sample[f] = np.roll(sample[f], shift, axis=1)
    if "pano" in sample:
        if (shift * width) % units:
            raise StreamError(f"panorama width {width} is not a multiple of its {units} token columns: "
                              "the image and its features cannot be rolled by the same heading")
        sample["pano"][...] = np.roll(sample["pano"], shift * width // units, axis=1)  # in its batch slot
    return float(geometry.wrap_degrees(float(meta["yaw"]) - shift / units * 360.0))


def batch_buffer(shape: tuple[int, ...], dtype: np.dtype, pool: BufferPool | None) -> torch.Tensor:
    """An uninitialised (B, ...) tensor for one batch field.

    Inside a DataLoader worker it lives in shared memory (as ``default_collate`` allocates it), so
    handing the batch to the main process copies nothing more; a plain tensor would be copied
    again into shared memory on its way out. Elsewhere it comes from ``pool`` when one is given.
    """
    dtype = np.dtype(dtype)
    if get_worker_info() is not None:
        storage = torch.UntypedStorage._new_shared(int(np.prod(shape)) * dtype.itemsize)
        return torch.empty(0, dtype=torch.from_numpy(np.empty(0, dtype)).dtype).set_(storage).view(shape)
    return torch.from_numpy(pool.take(shape, dtype) if pool else np.empty(shape, dtype))


def stacked(arrays: list[np.ndarray], pool: BufferPool | None = None) -> torch.Tensor:
    """One (B, ...) tensor of same-shaped arrays, copied once into a batch buffer."""
    out = batch_buffer((len(arrays), *arrays[0].shape), arrays[0].dtype, pool)
    np.stack(arrays, out=out.numpy())
    return out


def image_buffers(items: list[dict], members: dict[str, str], pool: BufferPool | None) -> dict[str, torch.Tensor]:
    """One (B, H, W, 3) uint8 channels-last buffer per requested image field, sized from the first
    sample's header; each sample's image is decoded straight into its slot.

    Images stay uint8 and channels-last, features float16: the least to copy between processes
    and to the GPU; the model permutes and converts on its own device.
    """
    out = {}
    for f in IMAGE_FIELDS:
        if f in members:
            ext = members[f]
            try:
                shape = image_shape(ext, items[0]["members"][ext])
            except MemberError as e:
                raise StreamError(f"sample {items[0]['key']}: {e}") from None
            out[f] = batch_buffer((len(items), *shape), np.uint8, pool)
    return out


def slots(images: dict[str, torch.Tensor], k: int) -> dict[str, np.ndarray]:
    """Sample ``k``'s slot of each image buffer."""
    return {f: t[k].numpy() for f, t in images.items()}


def pose_labels(metas: list[dict], yaws: list[float]) -> dict[str, torch.Tensor]:
    """Pose labels of a batch in the conventions of geometry.py (one vectorised call)."""
    cam_xy = np.array([[m["cam_x"], m["cam_y"]] for m in metas], np.float64)
    half = np.array([m["sat_size"] / 2 for m in metas])
    gsd = np.array([m["gsd"] for m in metas], np.float64)
    cam_en = np.stack(geometry.sat_pixel_to_enu(cam_xy[:, 0], cam_xy[:, 1], half, half, gsd), 1)
    r, t = geometry.pose_from_camera(cam_en, np.asarray(yaws, np.float64))
    return {"yaw": torch.tensor(yaws, dtype=torch.float32), "R": torch.from_numpy(r).float(),
            "t": torch.from_numpy(t).float(), "cam_xy": torch.from_numpy(cam_xy).float()}


def collate(samples: list[dict], pool: BufferPool | None, images: dict[str, torch.Tensor]) -> dict:
    """The batch dict; ``images`` are the batch's image buffers, already filled by the decode."""
    metas = [s["meta"] for s in samples]
    batch: dict = {"key": [s["key"] for s in samples], "city": [m["city"] for m in metas],
                   "is_pad": torch.tensor([s["is_pad"] for s in samples]), **images}
    for f, spec in stream_fields().items():  # as each stage declares (int8 + scales when so stored)
        if f in samples[0]:
            dtype = np.int8 if f"{f}_scale" in samples[0] else np.dtype(spec.dtype)
            batch[f] = stacked([np.asarray(s[f], dtype) for s in samples], pool)
        if f"{f}_scale" in samples[0]:
            batch[f"{f}_scale"] = stacked([s[f"{f}_scale"] for s in samples], pool)
    batch.update(pose_labels(metas, [s["yaw"] for s in samples]))
    batch["gsd"] = torch.tensor([m["gsd"] for m in metas], dtype=torch.float32)
    batch["sat_size"] = torch.tensor([m["sat_size"] for m in metas])
    return batch


class StreamLoader:
    """Iterable over batches for one rank, with epochs and a resumable, elastic state: the state
    counts global batches, so a run resumes on another world size or worker count."""

    def __init__(self, config: StreamConfig, epoch: int = 0, num_workers: int = 0,
                 rank: int | None = None, world_size: int | None = None, pin_memory: bool = False,
                 persistent_workers: bool = False):
        self.config, self.epoch, self.num_workers = config, epoch, num_workers
        self.loader_options = {"pin_memory": pin_memory, "persistent_workers": persistent_workers and num_workers > 0}
        self.rank, self.world = dist_info(rank, world_size)
        self.start, self.batches_done = 0, 0
        self._probe = ShardStream(config, epoch, self.rank, self.world)

    @property
    def manifest(self) -> dict:
        return self._probe.manifest

    def dataset(self) -> ShardStream:
        """The rank's IterableDataset from the current position on."""
        probe = self._probe  # resolved once: every epoch reuses the manifest and shard list
        return ShardStream(self.config, self.epoch, self.rank, self.world, self.global_done,
                           (probe.manifest, probe.refs, probe.members))

    @property
    def global_done(self) -> int:
        return self.start + self.batches_done * self.world

    def __len__(self) -> int:
        return len(self.dataset())

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.start, self.batches_done = epoch, 0, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "global_batches_done": self.global_done, "seed": self.config.seed,
                "batch_size": self.config.batch_size, "rank": self.rank, "world_size": self.world,
                "num_workers": self.num_workers, "selection": self.selection()}

    def selection(self) -> str:
        """What the stream covers (split, cities, keys) as a short hash: a resume must cover the same."""
        c = self.config
        chosen = [c.split, sorted(c.cities) if c.cities is not None else None,
                  sorted(c.keys) if c.keys is not None else None]
        return hashlib.sha256(repr(chosen).encode()).hexdigest()[:16]

    def load_state_dict(self, state: dict) -> None:
        """Resume from a saved state (rank 0's is enough), on any world size and worker count."""
        if "global_batches_done" not in state:
            raise StreamError("cannot resume: the stream state predates elastic resumption (no "
                              "global_batches_done); restart the epoch with set_epoch")
        for k in ("seed", "batch_size"):
            mine = {"seed": self.config.seed, "batch_size": self.config.batch_size}[k]
            if state[k] != mine:
                raise StreamError(f"cannot resume: the saved stream had {k}={state[k]}, this one {mine}")
        if state.get("selection", self.selection()) != self.selection():
            raise StreamError("cannot resume: the saved stream covered another split, city or key selection "
                              "(the order of positions would not be the same)")
        self.epoch, self.start, self.batches_done = state["epoch"], int(state["global_batches_done"]), 0

    def __iter__(self):
        loader = DataLoader(self.dataset(), batch_size=None, num_workers=self.num_workers, **self.loader_options)
        for batch in loader:
            self.batches_done += 1
            yield batch
        self.set_epoch(self.epoch)  # a finished pass: the next one replays the epoch (set_epoch to move on)



def key_list(value, name: str) -> tuple[str, ...]:
    """A filter's values: a list, a comma-separated string, or (``keys``) a file of one key per line."""
    if isinstance(value, (str, Path)) and name == "keys" and Path(value).is_file():
        return tuple(line.strip() for line in Path(value).read_text().splitlines() if line.strip())
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    if isinstance(value, (list, tuple, set, frozenset)) and all(isinstance(v, str) for v in value):
        return tuple(value)
    raise StreamError(f"{name}={value!r}: expected a list of names, a comma-separated string"
                      f"{' or a file of keys' if name == 'keys' else ''}")


def open_stream(dataset: str | Dataset, split: str, *, epoch: int = 0, num_workers: int = 0,
                rank: int | None = None, world_size: int | None = None, pin_memory: bool = False,
                persistent_workers: bool = False, **options) -> StreamLoader:
    """A resumable, distributed-aware stream of batches over one split of a prepared dataset.

    ``dataset``: a manifest URL, or a :class:`pipeline.dataset.Dataset` already opened (its manifest
    is not read again). ``options`` are :class:`StreamConfig`'s fields (``fields``, ``batch_size``,
    ``shuffle``, ``seed``, ``orientation``, ``even``, ``cache_dir``, ...), with its defaults.
    ``num_workers`` DataLoader processes split the rank's batches; ``decode_threads`` decode a batch
    in threads inside each process, which avoids copying decoded images between processes (often
    the faster way to use a few cores). ``headings="frozen"`` gives every sample of an ``unknown`` /
    ``20`` / ``30`` stream its fixed test heading (:func:`frozen_heading_change`). ``cities=`` and
    ``keys=`` (a list, or a file of one key per line) narrow the split, exactly and resumably. For a
    DataLoader of your own, take ``open_stream(...).dataset()`` (a :class:`ShardStream`).
    """
    url, manifest = (dataset.url, dataset.manifest) if isinstance(dataset, Dataset) else (dataset, None)
    known = set(StreamConfig.__dataclass_fields__) - {"manifest_url", "split", "manifest"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise StreamError(f"open_stream: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if "fields" in options:
        options["fields"] = tuple(options["fields"])
    if "orientation" in options:
        options["orientation"] = str(options["orientation"])
    for name in ("cities", "keys"):
        if options.get(name) is not None:
            options[name] = key_list(options[name], name)
    config = StreamConfig(manifest_url=url, split=split, manifest=manifest, **options)
    return StreamLoader(config, epoch, num_workers, rank, world_size, pin_memory, persistent_workers)


def token_width(dataset: Dataset) -> int:
    """Channels of the dataset's cached tokens: recorded in the manifest, else read from one sample."""
    width = dataset.feature_width()
    if width is None:  # a manifest written before the width was recorded
        first = next(iter(open_stream(dataset, "all", fields=("grd_dino", "meta"), batch_size=1, shuffle=False)))
        width = int(first["grd_dino"].shape[-1])
    return width
