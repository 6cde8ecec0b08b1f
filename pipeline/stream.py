"""Streaming loaders: a manifest URL and a split name -> batches of tensors for the model.

Every sample of the split is seen exactly once per epoch across all ranks and workers: the
epoch's shard order (seeded by seed and epoch) defines a sequence of N sample positions; rank r
reads positions [r L, (r + 1) L) with L = ceil(N / world) (``even="pad"``: the last ranks wrap
around and repeat at most world - 1 samples, flagged in ``batch["is_pad"]``) or L = N // world
(``even="drop"``: at most world - 1 samples are left out). Each rank's range is cut into
contiguous worker ranges; workers shuffle in a seeded buffer and batch. So every rank yields the
same number of batches (DDP never hangs), and the order depends only on (seed, epoch).
Resuming from ``state_dict()`` replays the deterministic stream without decoding what was
already consumed.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import random
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from pipeline.buffer_pool import BufferPool
from pipeline.dataset import Dataset
from pipeline.manifest import load_manifest, shard_url
from pipeline.members import MemberError, decode_image_into, decode_member, image_shape
from pipeline.model_stages import stream_members
from pipeline.remote import LocalVerifier, ShardCache, check_inside, check_relative_url, fetch_verified, is_local
from pipeline.shards import iter_samples
from pipeline.stages.features import decode_tokens
from viewbridge import geometry
from viewbridge.errors import UserError

# Stream field -> the tar member extensions that can hold it: the images stage's, then every model stage's.
FIELD_MEMBERS = {"pano": ("pano.jpg",), "sat": ("sat.png", "sat.jpg"), "meta": ("json",), **stream_members()}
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
    shuffle_buffer: int = 256
    cache_dir: str | None = None
    cache_bytes: int | None = None
    allow_unsafe: bool = False
    decode_threads: int = 1  # decode a batch's samples in threads (OpenCV releases the GIL)
    verify: str = "once"  # local shards: "once" (re-hash only when changed) | "always"
    headings: str = "random"  # random: drawn per (seed, epoch, key) | frozen: frozen_heading_change(key, orientation)
    dequantize: str = "cpu"  # int8 tokens: cpu (float16 batches) | device (int8 + <field>_scale; viewbridge.batch)
    manifest: dict | None = field(default=None, compare=False, repr=False)  # already loaded (pipeline.dataset)

    def __post_init__(self):
        """Refuse argument values the stream cannot honour, saying what is allowed."""
        checks = (
            (_positive_int(self.batch_size), f"batch_size={self.batch_size!r}: expected an integer >= 1"),
            (_positive_int(self.decode_threads), f"decode_threads={self.decode_threads!r}: expected an integer >= 1"),
            (_positive_int(self.shuffle_buffer), f"shuffle_buffer={self.shuffle_buffer!r}: expected an integer >= 1"),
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
    urls: dict[str, tuple[str, str, int]]  # stage -> (url, sha256, bytes)
    skip_keys: frozenset = field(default_factory=frozenset)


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
    members = {}
    for f in config.fields:
        if f not in FIELD_MEMBERS:
            raise StreamError(f"unknown field {f!r}; known: {', '.join(FIELD_MEMBERS)}")
        ext = next((e for e in FIELD_MEMBERS[f] if e in manifest["fields"]), None)
        if ext is None:
            raise StreamError(f"{config.manifest_url}: field {f!r} is not in this dataset (it has "
                              f"{', '.join(sorted(manifest['fields']))}); run its prepare stage first")
        members[f] = ext
    members.setdefault("meta", "json")
    stages = {manifest["fields"][ext]["stage"] for ext in members.values()}
    groups = ({s["group"] for s in manifest["shards"]} if config.split == "all"
              else set(manifest["splits"][config.split]))
    by_name: dict[str, dict] = {}
    for entry in manifest["shards"]:
        if entry["group"] in groups:
            by_name.setdefault(entry["name"], {})[entry["stage"]] = entry
    refs = []
    for name, entries in by_name.items():
        missing_stage = stages - set(entries)
        if missing_stage:
            raise StreamError(f"{config.manifest_url}: shard {name} has no {sorted(missing_stage)} stage")
        urls, skip = {}, set()
        for stage in stages:
            e = entries[stage]
            if not config.allow_unsafe:
                check_relative_url(e["url"], config.manifest_url)
            urls[stage] = (shard_url(config.manifest_url, e["url"]), e["sha256"], e["bytes"])
            skip |= set(e.get("missing_keys", []))
        refs.append(ShardRef(name, entries["images"]["nsamples"] - len(skip), urls, frozenset(skip)))
    return manifest, refs, members


def buffer_shuffle(items: Iterator, size: int, rng: random.Random) -> Iterator:
    """A seeded shuffle buffer: once ``size`` items are held, each new one releases a random held
    item; the last ones come out in random order. Deterministic for the same ``rng`` seed."""
    held: list = []
    for item in items:
        held.append(item)
        if len(held) >= size:
            k = rng.randrange(len(held))
            held[k], held[-1] = held[-1], held[k]
            yield held.pop()
    rng.shuffle(held)
    yield from held


def epoch_order(refs: list[ShardRef], shuffle: bool, seed: int, epoch: int) -> list[ShardRef]:
    if not shuffle:
        return list(refs)
    order = list(refs)
    random.Random(f"{seed}/{epoch}/shards").shuffle(order)
    return order


def rank_range(total: int, rank: int, world: int, even: str) -> tuple[int, int]:
    """[start, stop) positions of a rank; stop may exceed ``total`` (wrap-around padding)."""
    if even == "pad":
        length = math.ceil(total / world)
    elif even == "drop":
        length = total // world
    else:
        raise StreamError(f"even={even!r}: expected 'pad' or 'drop'")
    return rank * length, (rank + 1) * length


def worker_range(start: int, stop: int, worker: int, workers: int) -> tuple[int, int]:
    length = stop - start
    base, extra = divmod(length, workers)
    lo = start + worker * base + min(worker, extra)
    return lo, lo + base + (1 if worker < extra else 0)


def reads_for(order: list[ShardRef], start: int, stop: int) -> list[tuple[ShardRef, int, int, bool]]:
    """(shard, lo, hi, is_pad) in-shard index ranges covering positions [start, stop)."""
    total = sum(r.count for r in order)
    if total == 0:
        return []
    offsets = np.cumsum([0] + [r.count for r in order])
    reads = []
    pos = start
    while pos < stop:
        p = pos % total
        i = int(np.searchsorted(offsets, p, side="right") - 1)
        lo = p - offsets[i]
        take = min(order[i].count - lo, stop - pos)
        reads.append((order[i], int(lo), int(lo + take), pos >= total))
        pos += take
    return reads


def batches_per_worker(config: StreamConfig, total: int, rank: int, world: int, workers: int):
    start, stop = rank_range(total, rank, world, config.even)
    return [math.ceil((hi - lo) / config.batch_size)
            for lo, hi in (worker_range(start, stop, w, workers) for w in range(workers))]


def resume_point(batches_done: int, counts: list[int]) -> tuple[list[int], int]:
    """Batches each worker delivered after ``batches_done`` round-robin batches, and the worker
    that delivers the next one (DataLoader order: cycle over workers, skipping exhausted ones)."""
    done = [0] * len(counts)
    w, k = 0, 0
    while k < batches_done and any(d < c for d, c in zip(done, counts, strict=True)):
        if done[w] < counts[w]:
            done[w] += 1
            k += 1
        w = (w + 1) % len(counts)
    return done, w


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


class _Opener:
    """Remote shards: verified on every fetch (or once, on cache fill). Local shards: verified once
    and trusted while unchanged (``verify="always"`` re-hashes every read)."""

    def __init__(self, config: StreamConfig):
        self.cache = ShardCache(config.cache_dir, config.cache_bytes) if config.cache_dir else None
        self.local = LocalVerifier(always=config.verify == "always")
        self.manifest_url, self.allow_unsafe = config.manifest_url, config.allow_unsafe

    def open(self, url: str, sha256: str, nbytes: int):
        if is_local(url):
            if not self.allow_unsafe:
                check_inside(url, self.manifest_url)
            return self.local.open(url, sha256, nbytes)
        if self.cache:
            return open(self.cache.get(url, sha256, nbytes), "rb")
        return io.BytesIO(fetch_verified(url, sha256, nbytes))


def opened_ahead(opener: _Opener, reads: list, stages) -> Iterator[tuple[tuple, dict]]:
    """(read, {stage: open shard file}) for each read, the next read's shards fetched (and
    verified) in a thread while this one is decoded: a remote fetch overlaps the decoding."""
    def open_all(ref: ShardRef) -> dict:
        return {stage: opener.open(*ref.urls[stage]) for stage in stages}

    with ThreadPoolExecutor(1) as fetcher:
        ahead: deque = deque()
        for read in reads:
            ahead.append((read, fetcher.submit(open_all, read[0])))
            if len(ahead) > 1:
                done, files = ahead.popleft()
                yield done, files.result()
        while ahead:
            done, files = ahead.popleft()
            yield done, files.result()


class ShardStream(IterableDataset):
    """The per-rank dataset; each DataLoader worker reads its own contiguous range."""

    def __init__(self, config: StreamConfig, epoch: int, rank: int, world: int, workers: int,
                 skip_batches: list[int] | None = None, first_worker: int = 0, resolved: tuple | None = None):
        super().__init__()
        self.config, self.epoch, self.rank, self.world = config, epoch, rank, world
        self.workers = max(workers, 1)
        self.manifest, self.refs, self.members = resolved or resolve(config)
        self.skip_batches = skip_batches or [0] * self.workers
        self.first_worker = first_worker  # DataLoader worker 0 reads this logical worker's range

    @property
    def total(self) -> int:
        return sum(r.count for r in self.refs)

    def _raw(self, worker: int) -> Iterator[dict]:
        order = epoch_order(self.refs, self.config.shuffle, self.config.seed, self.epoch)
        start, stop = rank_range(self.total, self.rank, self.world, self.config.even)
        lo, hi = worker_range(start, stop, worker, self.workers)
        opener = _Opener(self.config)
        wanted = {}
        for field_name, ext in self.members.items():
            stage = self.manifest["fields"][ext]["stage"]
            wanted.setdefault(stage, set()).add(ext)
            if f"{field_name}.scale.npy" in self.manifest["fields"]:
                wanted[stage].add(f"{field_name}.scale.npy")
        for (ref, a, b, is_pad), files in opened_ahead(opener, reads_for(order, lo, hi), wanted):
            iters = {stage: iter_samples(files[stage], ref.urls[stage][0], select=exts.__contains__)
                     for stage, exts in wanted.items()}
            index = 0
            primary = iters.pop("images")
            pending = {stage: next(it, None) for stage, it in iters.items()}
            for key, sample in primary:
                complete = True
                for stage, it in iters.items():
                    item = pending[stage]
                    if item is not None and item[0] == key:
                        sample.update(item[1])
                        pending[stage] = next(it, None)
                    else:
                        complete = False
                if not complete or key in ref.skip_keys:
                    if key not in ref.skip_keys:
                        raise StreamError(f"{ref.name}: sample {key} is missing from a stage's shard "
                                          "but not listed in its missing_keys")
                    continue
                if a <= index < b:
                    yield {"key": key, "members": sample, "is_pad": is_pad}
                index += 1
                if index >= b:
                    break

    def __iter__(self):
        info = get_worker_info()
        worker = ((info.id if info else 0) + self.first_worker) % self.workers
        raw = self._raw(worker)
        if self.config.shuffle:
            rng = random.Random(f"{self.config.seed}/{self.epoch}/{self.rank}/{worker}")
            raw = buffer_shuffle(raw, self.config.shuffle_buffer, rng)
        batches = self._batches(raw, self.skip_batches[worker])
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

    def _batches(self, raw: Iterator[dict], skip: int) -> Iterator[list[dict]]:
        """Undecoded batches, the first ``skip`` left out (resume)."""
        batch, skipped = [], 0
        for item in raw:
            batch.append(item)
            if len(batch) == self.config.batch_size:
                if skipped < skip:
                    skipped += 1
                else:
                    yield batch
                batch = []
        if batch and skipped >= skip:
            yield batch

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
    for f in ("grd_dino", "sat_dino", "height"):  # float16 as stored (or int8 + scales): the least to move
        if f in samples[0]:
            dtype = np.int8 if f"{f}_scale" in samples[0] else np.float16
            batch[f] = stacked([np.asarray(s[f], dtype) for s in samples], pool)
        if f"{f}_scale" in samples[0]:
            batch[f"{f}_scale"] = stacked([s[f"{f}_scale"] for s in samples], pool)
    if "height_layer" in samples[0]:
        layers = np.stack([s["height_layer"] for s in samples]).astype(np.int64)
        batch["height_layer"] = torch.from_numpy(layers)
    batch.update(pose_labels(metas, [s["yaw"] for s in samples]))
    batch["gsd"] = torch.tensor([m["gsd"] for m in metas], dtype=torch.float32)
    batch["sat_size"] = torch.tensor([m["sat_size"] for m in metas])
    return batch


class StreamLoader:
    """Iterable over batches for one rank, with epochs and a resumable state."""

    def __init__(self, config: StreamConfig, epoch: int = 0, num_workers: int = 0,
                 rank: int | None = None, world_size: int | None = None):
        self.config, self.epoch, self.num_workers = config, epoch, num_workers
        self.rank, self.world = dist_info(rank, world_size)
        self.batches_done = 0
        self._probe = ShardStream(config, epoch, self.rank, self.world, max(num_workers, 1))

    @property
    def manifest(self) -> dict:
        return self._probe.manifest

    def _counts(self) -> list[int]:
        return batches_per_worker(self.config, self._probe.total, self.rank, self.world,
                                  max(self.num_workers, 1))

    def __len__(self) -> int:
        return sum(self._counts())

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.batches_done = epoch, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "batches_done": self.batches_done, "seed": self.config.seed,
                "rank": self.rank, "world_size": self.world, "num_workers": self.num_workers}

    def load_state_dict(self, state: dict) -> None:
        for k in ("seed", "world_size", "num_workers"):
            mine = {"seed": self.config.seed, "world_size": self.world, "num_workers": self.num_workers}[k]
            if state[k] != mine:
                raise StreamError(f"cannot resume: the saved stream had {k}={state[k]}, this one {mine}")
        self.epoch, self.batches_done = state["epoch"], state["batches_done"]

    def __iter__(self):
        skip, first = resume_point(self.batches_done, self._counts())
        probe = self._probe  # resolved once: every epoch reuses the manifest and shard list
        dataset = ShardStream(self.config, self.epoch, self.rank, self.world, max(self.num_workers, 1), skip, first,
                              (probe.manifest, probe.refs, probe.members))
        loader = DataLoader(dataset, batch_size=None, num_workers=self.num_workers)
        for batch in loader:
            self.batches_done += 1
            yield batch
        self.batches_done = 0  # a finished pass: the next one replays the epoch (set_epoch to move on)


def open_stream(dataset: str | Dataset, split: str, *, fields=("pano", "sat", "meta"), batch_size: int = 24,
                shuffle: bool = True, seed: int = 0, epoch: int = 0, num_workers: int = 0,
                orientation: str = "known", rank: int | None = None, world_size: int | None = None,
                even: str = "pad", cache_dir: str | None = None, cache_bytes: int | None = None,
                shuffle_buffer: int = 256, allow_unsafe: bool = False,
                decode_threads: int = 1, verify: str = "once", headings: str = "random",
                dequantize: str = "cpu") -> StreamLoader:
    """A resumable, distributed-aware stream of batches over one split of a prepared dataset.

    ``dataset``: a manifest URL, or a :class:`pipeline.dataset.Dataset` already opened (its manifest
    is not read again). ``num_workers`` DataLoader processes split the rank's samples;
    ``decode_threads`` decode a batch in threads inside each process, which avoids copying decoded
    images between processes (often the faster way to use a few cores). ``headings="frozen"`` gives
    every sample of an ``unknown`` / ``20`` / ``30`` stream its fixed test heading
    (:func:`frozen_heading_change`).
    """
    url, manifest = (dataset.url, dataset.manifest) if isinstance(dataset, Dataset) else (dataset, None)
    config = StreamConfig(manifest_url=url, split=split, fields=tuple(fields), batch_size=batch_size,
                          shuffle=shuffle, seed=seed, orientation=str(orientation), even=even,
                          shuffle_buffer=shuffle_buffer, cache_dir=cache_dir, cache_bytes=cache_bytes,
                          allow_unsafe=allow_unsafe, decode_threads=decode_threads, verify=verify,
                          headings=headings, dequantize=dequantize, manifest=manifest)
    return StreamLoader(config, epoch, num_workers, rank, world_size)
