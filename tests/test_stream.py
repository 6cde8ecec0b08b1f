"""Streams: exactly once per epoch across ranks and workers, deterministic, resumable, safe."""

import json
import math
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.storage.remote import ShardChecksumError, UnsafeManifestError
from pipeline.stream import StreamError, open_stream
from pipeline.stream.buffer_pool import BufferPool
from viewbridge import geometry


@pytest.fixture(scope="module")
def dataset(small_dataset):
    return small_dataset


def _split_keys(dataset, protocol="same_area", role="train"):
    rows = pq.read_table(dataset / "index.parquet").to_pylist()
    return {r["key"] for r in rows if r[protocol] == role}


def _epoch(dataset, world, workers, epoch=0, seed=0, even="pad", split="same_area/train"):
    per_rank = []
    for rank in range(world):
        loader = open_stream(str(dataset / "manifest.json"), split, fields=("meta",), batch_size=2,
                             seed=seed, epoch=epoch, num_workers=workers, rank=rank, world_size=world,
                             even=even)
        batches = list(loader)
        assert len(batches) == len(loader)
        per_rank.append(batches)
    return per_rank


@pytest.mark.parametrize("world", [1, 2, 3])
@pytest.mark.parametrize("workers", [0, 2])
def test_exactly_once_and_equal_batches(dataset, world, workers):
    expected = _split_keys(dataset)
    per_rank = _epoch(dataset, world, workers)
    assert len({len(b) for b in per_rank}) == 1  # every rank the same number of batches
    real = Counter(k for batches in per_rank for b in batches
                   for k, pad in zip(b["key"], b["is_pad"], strict=True) if not pad)
    assert set(real) == expected and set(real.values()) == {1}
    batches = [b for rank in per_rank for b in rank]
    pad_batches = [b for b in batches if b["is_pad"].all()]
    assert len(pad_batches) < world  # whole wrap-around batches round the count up to a multiple of world
    assert sum(int(b["is_pad"].sum()) for b in batches) == sum(len(b["key"]) for b in pad_batches)
    assert len(batches) == world * math.ceil(math.ceil(len(expected) / 2) / world)


def test_worker_and_thread_batches_hold_the_same_pixels_as_in_process_ones(dataset):
    """Batches built in DataLoader workers (written straight into shared memory) or decoded in
    threads (collated in their own thread, batches in flight) equal in-process ones, in order."""
    def by_key(**kw):
        out = {}
        for b in open_stream(str(dataset / "manifest.json"), "same_area/train", fields=("pano", "sat", "meta"),
                             batch_size=3, shuffle=False, **kw):
            for i, key in enumerate(b["key"]):
                out[key] = (b["pano"][i].clone(), b["sat"][i].clone(), b["t"][i].clone())
        return out

    ref = by_key()
    for kw in ({"num_workers": 2}, {"decode_threads": 3}, {"num_workers": 2, "decode_threads": 2}):
        got = by_key(**kw)
        assert got.keys() == ref.keys(), kw
        if "num_workers" not in kw:
            assert list(got) == list(ref), kw  # threads keep the in-process order
        for key, (pano, sat, t) in ref.items():
            assert got[key][0].equal(pano) and got[key][1].equal(sat) and got[key][2].equal(t), (kw, key)


@pytest.mark.parametrize("threads", [1, 2])
def test_reused_batch_buffers_never_change_a_batch_still_held(dataset, threads):
    """Batches kept by the consumer hold the pixels they had when they arrived, while buffers of
    dropped batches are reused (one pass keeping every batch, one dropping each after a copy)."""
    kw = dict(fields=("pano", "sat", "meta"), batch_size=2, shuffle=False, decode_threads=threads)
    url = str(dataset / "manifest.json")
    copies, buffers = [], set()
    for b in open_stream(url, "same_area/train", **kw):
        copies.append((b["pano"].clone(), b["sat"].clone()))
        buffers.add(b["pano"].data_ptr())
    kept = list(open_stream(url, "same_area/train", **kw))
    assert len(kept) == len(copies) > len(buffers)  # dropped batches' buffers came back
    for b, (pano, sat) in zip(kept, copies, strict=True):
        assert b["pano"].equal(pano) and b["sat"].equal(sat)


def test_buffer_pool_hands_out_only_buffers_nothing_refers_to():
    pool = BufferPool(per_shape=2)
    batch = torch.from_numpy(pool.take((2, 3), np.uint8))
    row = batch[1]
    del batch
    assert not np.shares_memory(pool.take((2, 3), np.uint8), row.numpy())  # a view keeps it held
    address = row.data_ptr() - 3
    del row
    assert pool.take((2, 3), np.uint8).ctypes.data == address  # nothing refers to it: handed out again
    held = [pool.take((2, 3), np.uint8) for _ in range(3)]  # none free: a fresh one, the pool stays bounded
    assert len({a.ctypes.data for a in held}) == 3 and len(pool._buffers[((2, 3), "|u1")]) == 2


def test_threaded_stream_resumes_and_stops_cleanly(dataset):
    url = str(dataset / "manifest.json")
    kw = dict(fields=("pano", "meta"), batch_size=2, epoch=1, decode_threads=2)
    full = [b["key"] for b in open_stream(url, "same_area/train", **kw)]
    first = open_stream(url, "same_area/train", **kw)
    head = []
    for b in first:  # leaving mid-epoch shuts the decode threads down
        head.append(b["key"])
        if len(head) == 2:
            break
    resumed = open_stream(url, "same_area/train", **kw)
    resumed.load_state_dict(first.state_dict())
    assert head + [b["key"] for b in resumed] == full


def test_drop_policy_leaves_out_less_than_world_batches(dataset):
    expected = _split_keys(dataset)
    per_rank = _epoch(dataset, 3, 0, even="drop")
    seen = [k for batches in per_rank for b in batches for k in b["key"]]
    assert len(seen) == len(set(seen)) and set(seen) <= expected
    assert len(expected) - len(seen) < 3 * 2  # world whole batches of 2
    assert all(len(b["key"]) == 2 for batches in per_rank for b in batches)
    assert len({sum(len(b["key"]) for b in batches) for batches in per_rank}) == 1


def _order(dataset, **kw):
    return [k for batches in _epoch(dataset, 1, 2, **kw) for b in batches for k in b["key"]]


def test_order_is_a_function_of_seed_and_epoch(dataset):
    a = _order(dataset, epoch=0)
    assert _order(dataset, epoch=0) == a
    assert _order(dataset, epoch=1) != a and sorted(_order(dataset, epoch=1)) == sorted(a)
    assert _order(dataset, epoch=0, seed=1) != a


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_repeats_and_skips_nothing(dataset, workers):
    url = str(dataset / "manifest.json")
    kw = dict(fields=("meta",), batch_size=2, epoch=2, num_workers=workers)
    full = [b["key"] for b in open_stream(url, "cross_area/test", **kw)]
    first = open_stream(url, "cross_area/test", **kw)
    head = []
    for b in first:
        head.append(b["key"])
        if len(head) == 3:
            break
    state = json.loads(json.dumps(first.state_dict()))  # survives a checkpoint file
    resumed = open_stream(url, "cross_area/test", **kw)
    resumed.load_state_dict(state)
    tail = [b["key"] for b in resumed]
    assert head + tail == full


def test_a_loader_can_be_iterated_again(dataset):
    loader = open_stream(str(dataset / "manifest.json"), "same_area/test", fields=("meta",), batch_size=3)
    first = [b["key"] for b in loader]
    assert first and [b["key"] for b in loader] == first
    loader.set_epoch(1)
    assert sorted(k for b in loader for k in b["key"]) == sorted(k for ks in first for k in ks)


def test_unknown_orientation_labels_match_the_pixel_roll(dataset):
    url = str(dataset / "manifest.json")
    known = {k: (p, c, t) for b in open_stream(url, "same_area/test", fields=("pano", "meta"),
                                                  shuffle=False, batch_size=4)
             for k, p, c, t in zip(b["key"], b["pano"], b["cam_xy"], b["t"], strict=True)}
    yaws = []
    for b in open_stream(url, "same_area/test", fields=("pano", "meta"), shuffle=False, batch_size=4,
                         orientation="unknown", seed=3):
        for k, pano, yaw, r, t, gsd, size in zip(b["key"], b["pano"], b["yaw"], b["R"], b["t"], b["gsd"],
                                                 b["sat_size"], strict=True):
            ref, cam_xy, t_known = known[k]
            assert ref.shape[-1] == 3  # channels-last uint8 RGB
            width = ref.shape[1]
            shift = -float(yaw) / 360 * width  # the roll that the label says was applied
            assert abs(shift - round(shift)) < 1e-3
            assert np.array_equal(pano.numpy(), np.roll(ref.numpy(), int(round(shift)), axis=1))
            cam_en = np.array([(cam_xy[0] - size / 2) * gsd, -(cam_xy[1] - size / 2) * gsd])
            # t = -R c, not -c: the camera maps to the ground-frame origin.
            np.testing.assert_allclose(r.numpy() @ cam_en + t.numpy(), 0, atol=1e-4)
            rr, tt = geometry.pose_from_camera(cam_en, float(yaw))
            np.testing.assert_allclose(t.numpy(), tt, atol=1e-4)
            yaws.append(float(yaw))
    assert np.ptp(yaws) > 90  # headings are spread over the circle
    for b in open_stream(url, "same_area/test", fields=("meta",), orientation="20", batch_size=8):
        assert float(b["yaw"].abs().max()) <= 20.0 + 360 / 256


def _first_shard(root, split="same_area/test"):
    manifest = json.loads((root / "manifest.json").read_text())
    group = manifest["splits"][split][0]
    return next(s["url"] for s in manifest["shards"] if s["group"] == group)


def test_flipped_byte_and_truncation_are_caught_naming_the_shard(dataset_copy):
    shard = _first_shard(dataset_copy)
    path = dataset_copy / shard
    data = bytearray(path.read_bytes())
    data[700] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(ShardChecksumError, match=shard.replace("/", ".")):
        list(open_stream(str(dataset_copy / "manifest.json"), "same_area/test", shuffle=False))
    path.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ShardChecksumError, match="corrupted shard"):
        list(open_stream(str(dataset_copy / "manifest.json"), "same_area/test", shuffle=False))


def test_pipe_url_is_refused_unless_allowed(dataset_copy):
    manifest = json.loads((dataset_copy / "manifest.json").read_text())
    manifest["shards"][0]["url"] = "pipe:cat /etc/passwd"
    (dataset_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UnsafeManifestError, match="pipe:"):
        open_stream(str(dataset_copy / "manifest.json"), "same_area/test")


def test_unknown_split_and_field_are_clear_errors(dataset):
    with pytest.raises(StreamError, match="no split 'same_area/trian'"):
        open_stream(str(dataset / "manifest.json"), "same_area/trian")
    with pytest.raises(StreamError, match="field 'grd_dino' is not in this dataset"):
        open_stream(str(dataset / "manifest.json"), "same_area/test", fields=("grd_dino",))


def test_our_tar_reader_yields_what_webdataset_reads(dataset):
    """Shards are WebDataset tars: webdataset's own pipeline reads the same samples, members and bytes
    as the seekable reader the stream uses (and a member filter only drops members)."""
    import webdataset as wds

    from pipeline.storage.shards import iter_samples

    tars = sorted((dataset / "shards").rglob("*.tar"))
    assert tars
    for tar in tars:
        with open(tar, "rb") as f:
            ours = list(iter_samples(f, str(tar)))
        theirs = [(s.pop("__key__"), {k: v for k, v in s.items() if not k.startswith("__")})
                  for s in wds.WebDataset(str(tar), shardshuffle=False, empty_check=False)]
        assert ours == theirs and ours
        with open(tar, "rb") as f:
            only_json = list(iter_samples(f, str(tar), select={"json"}.__contains__))
        assert only_json == [(k, {"json": m["json"]}) for k, m in ours]


@pytest.mark.parametrize("workers", [0, 1, 3])
def test_a_users_own_dataloader_over_the_public_dataset_yields_each_sample_once(dataset, workers):
    from torch.utils.data import DataLoader

    from pipeline.stream import ShardStream, StreamConfig

    expected = _split_keys(dataset)
    config = StreamConfig(str(dataset / "manifest.json"), "same_area/train", fields=("meta",), batch_size=2)
    stream = ShardStream(config, epoch=1, rank=0, world=1)
    keys = [k for b in DataLoader(stream, batch_size=None, num_workers=workers, persistent_workers=workers > 0,
                                  pin_memory=False) for k in b["key"]]
    assert sorted(keys) == sorted(expected) and len(keys) == len(expected)


def test_the_batch_sequence_does_not_depend_on_the_worker_count(dataset):
    url = str(dataset / "manifest.json")
    runs = [[b["key"] for b in open_stream(url, "same_area/train", fields=("meta",), batch_size=2, epoch=3,
                                           num_workers=w, rank=1, world_size=2)] for w in (0, 2, 3)]
    assert runs[0] == runs[1] == runs[2]


def test_two_ranks_stopped_mid_epoch_resume_on_three_and_cover_the_epoch_once(dataset):
    url = str(dataset / "manifest.json")
    kw = dict(fields=("meta",), batch_size=2, epoch=1)
    expected = _split_keys(dataset)
    seen: list[str] = []
    states = []
    for rank in range(2):
        loader = open_stream(url, "same_area/train", num_workers=2, rank=rank, world_size=2, **kw)
        for k, b in enumerate(loader):
            seen += [key for key, pad in zip(b["key"], b["is_pad"], strict=True) if not pad]
            if k == 1:  # two batches each, then the job stops
                break
        states.append(json.loads(json.dumps(loader.state_dict())))
    assert states[0]["global_batches_done"] == 4
    resumed = []
    for rank in range(3):
        loader = open_stream(url, "same_area/train", num_workers=rank % 2, rank=rank, world_size=3, **kw)
        loader.load_state_dict(states[0])  # rank 0's state is enough
        resumed.append(list(loader))
    assert len({len(r) for r in resumed}) == 1  # DDP: equal batch counts after the change of size
    seen += [key for r in resumed for b in r for key, pad in zip(b["key"], b["is_pad"], strict=True) if not pad]
    assert sorted(seen) == sorted(expected) and len(seen) == len(expected)
