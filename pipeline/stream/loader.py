"""The loader: a rank's batches, resumable and elastic. :class:`ShardStream` is one rank's
IterableDataset of ready batches, :class:`StreamLoader` the iterable over epochs with its state, and
:func:`open_stream` takes the options once."""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from pipeline.storage.dataset import Dataset
from pipeline.stream.batching import collate, image_buffers, slots
from pipeline.stream.buffer_pool import BufferPool
from pipeline.stream.decoding import decode_sample
from pipeline.stream.options import StreamConfig, StreamError, dist_info, key_list
from pipeline.stream.order import EpochOrder, batch_ids, shard_order
from pipeline.stream.plan import resolve
from pipeline.stream.reading import OpenShards, ShardOpener


class ShardStream(IterableDataset):
    """One rank's share of a split: an IterableDataset of ready batches, usable in any DataLoader.

    ``DataLoader(stream, batch_size=None, num_workers=W, pin_memory=..., persistent_workers=...)``
    yields every sample of the rank exactly once for any ``W`` (batches split by ``get_worker_info``),
    in the same order (pipeline/stream/order.py). ``start`` is the first global batch (a resume)."""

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
        shards = OpenShards(ShardOpener(self.config), self._wanted(), [self._shards[i] for i in needed],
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


def open_stream(dataset: str | Dataset, split: str, *, epoch: int = 0, num_workers: int = 0,
                rank: int | None = None, world_size: int | None = None, pin_memory: bool = False,
                persistent_workers: bool = False, **options) -> StreamLoader:
    """A resumable, distributed-aware stream of batches over one split of a prepared dataset.

    ``dataset``: a manifest URL, or a :class:`pipeline.storage.dataset.Dataset` already opened (its manifest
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
