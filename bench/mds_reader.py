"""MosaicML streaming side of bench/stream_throughput.py. Runs in its own virtual environment
(mosaicml-streaming pins numpy<2.2 and must never be a project dependency); imports nothing from
this project. Converts the images-stage tars to MDS, then times a StreamingDataset read with the
same decode as our stream.

    /path/to/mds-venv/bin/python bench/mds_reader.py SHARD_DIR MDS_DIR BATCH WORKERS
"""

import sys
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from streaming import MDSWriter, StreamingDataset
from torch.utils.data import DataLoader


def convert(shards: Path, out: Path) -> int:
    n = 0
    with MDSWriter(out=str(out), columns={"key": "str", "pano": "bytes", "sat": "bytes", "json": "bytes"},
                   size_limit=1 << 26) as writer:
        for tar_path in sorted(shards.rglob("*.tar")):
            members = {}
            with tarfile.open(tar_path) as tar:
                for m in tar:
                    key, _, ext = m.name.partition(".")
                    members.setdefault(key, {})[ext] = tar.extractfile(m).read()
            for key, s in members.items():
                sat = next(v for k, v in s.items() if k.startswith("sat."))
                writer.write({"key": key, "pano": s["pano.jpg"], "sat": sat, "json": s["json"]})
                n += 1
    return n


class Decoded(StreamingDataset):
    def __getitem__(self, i):
        s = super().__getitem__(i)
        pano = cv2.imdecode(np.frombuffer(s["pano"], np.uint8), cv2.IMREAD_COLOR)
        sat = cv2.imdecode(np.frombuffer(s["sat"], np.uint8), cv2.IMREAD_COLOR)
        def chw(img):
            return torch.from_numpy(np.ascontiguousarray(img[..., ::-1].transpose(2, 0, 1)))

        return {"key": s["key"], "pano": chw(pano), "sat": chw(sat)}


def main() -> None:
    shards, out, batch, workers = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    if not (out / "index.json").exists():
        convert(shards, out)
    if workers == 0:  # pinned to one core by the caller: one intra-op thread, as for the other loaders
        torch.set_num_threads(1)
    ds = Decoded(local=str(out), batch_size=batch, shuffle=True, shuffle_seed=0)
    loader = DataLoader(ds, batch_size=batch, num_workers=workers)
    for _ in loader:  # warm-up epoch (page cache, worker start-up)
        pass
    start, n = time.perf_counter(), 0
    for b in loader:
        n += len(b["key"])
    print(f"{n / (time.perf_counter() - start):.2f}")


if __name__ == "__main__":
    main()
