"""Streaming loaders: a manifest URL and a split name -> batches of tensors for the model.

Every sample of the split is seen exactly once per epoch across all ranks and workers, in one
global order per (seed, epoch) that ranks take round-robin by batch (pipeline/stream/order.py:
padding, dropping, elastic resumption, worker independence). A worker reads one sample at a time
from its shards (a tar's headers indexed once, members read by offset), with the next shards
opened, fetched and verified ahead in a thread. Resuming from ``state_dict()`` starts at the first
global batch not yet delivered, without decoding what was already consumed.

The package, by concern: ``options`` (the settings, checked once), ``plan`` (a split's shards and
members), ``order`` (the epoch's global order and its partition over ranks and workers), ``reading``
(opening, verifying and indexing shards), ``decoding`` (one sample), ``batching`` (the batch dict),
``loader`` (the IterableDataset, the resumable loader, :func:`open_stream`) and ``interop``
(webdataset's own pipeline over a manifest).

May import: the model-stage registry, the array stages, storage, settings and ``viewbridge``;
never the prepare job or a command.
"""

from pipeline.stream.batching import pose_labels
from pipeline.stream.loader import ShardStream, StreamLoader, open_stream, token_width
from pipeline.stream.options import StreamConfig, StreamError, dist_info, frozen_heading_change, key_list

__all__ = ["ShardStream", "StreamConfig", "StreamError", "StreamLoader", "dist_info", "frozen_heading_change",
           "key_list", "open_stream", "pose_labels", "token_width"]
