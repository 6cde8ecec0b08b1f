"""Batching: decoded samples -> one dict of tensors. Each field is stacked as its stage declares
(``StreamField.dtype``), images go into shared-memory or pooled buffers, pose labels follow
geometry.py's conventions."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import get_worker_info

from pipeline.model_stages import stream_fields
from pipeline.storage.members import MemberError, image_shape
from pipeline.stream.buffer_pool import BufferPool
from pipeline.stream.options import StreamError
from pipeline.stream.plan import IMAGE_FIELDS
from viewbridge import geometry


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
