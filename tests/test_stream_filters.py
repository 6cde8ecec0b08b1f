"""Streams narrowed by city or by a key list: every chosen sample exactly once, across ranks, and
resumable like the full split."""

import json

import pyarrow.parquet as pq
import pytest

from pipeline.stream import StreamError, open_stream

SPLIT = "same_area/train"


def _keys(loader) -> list[str]:
    return [k for batch in loader for k, pad in zip(batch["key"], batch["is_pad"].tolist(), strict=True) if not pad]


@pytest.fixture(scope="module")
def index(small_dataset):
    rows = pq.read_table(small_dataset / "index.parquet").to_pylist()
    return [r for r in rows if r["same_area"] == "train"]


def test_a_city_filter_yields_that_citys_samples_once_over_two_ranks(small_dataset, index):
    manifest = str(small_dataset / "manifest.json")
    want = sorted(r["key"] for r in index if r["city"] in ("Seattle", "Chicago"))
    seen = []
    for rank in (0, 1):
        seen += _keys(open_stream(manifest, SPLIT, fields=("meta",), batch_size=2, rank=rank, world_size=2,
                                  cities=["Seattle", "Chicago"]))
    assert sorted(seen) == want and len(want) > 2


def test_a_key_file_yields_exactly_its_keys_and_resumes_where_it_stopped(small_dataset, index, tmp_path):
    manifest = str(small_dataset / "manifest.json")
    chosen = sorted(r["key"] for r in index)[::2]
    (tmp_path / "keys.txt").write_text("\n".join(chosen) + "\n")
    options = dict(fields=("meta",), batch_size=2, seed=3, keys=str(tmp_path / "keys.txt"))
    whole = _keys(open_stream(manifest, SPLIT, **options))
    assert sorted(whole) == chosen
    first = open_stream(manifest, SPLIT, **options)
    batches = iter(first)
    head = [k for k in next(batches)["key"]]
    state = json.loads(json.dumps(first.state_dict()))
    resumed = open_stream(manifest, SPLIT, **options)
    resumed.load_state_dict(state)
    assert head + _keys(resumed) == whole  # the same order, nothing twice, nothing lost
    narrower = open_stream(manifest, SPLIT, **{**options, "keys": chosen[:-1]})
    with pytest.raises(StreamError, match="cannot resume: the saved stream covered another split, city or key"):
        narrower.load_state_dict(state)


def test_filters_that_match_nothing_in_the_split_are_refused(small_dataset, index):
    manifest = str(small_dataset / "manifest.json")
    with pytest.raises(StreamError, match="has no samples of Atlantis; its cities: Chicago, NewYork"):
        open_stream(manifest, SPLIT, fields=("meta",), cities="Atlantis")
    other = next(r["key"] for r in pq.read_table(small_dataset / "index.parquet").to_pylist()
                 if r["same_area"] == "test")
    with pytest.raises(StreamError, match=r"1 of the 2 keys are not among its samples \(first: " + other):
        open_stream(manifest, SPLIT, fields=("meta",), keys=[index[0]["key"], other])
