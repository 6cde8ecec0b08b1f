"""The raw-file baseline: a loader that reads VIGOR the way FG2 and CCVPE do.

Per sample it opens the full-resolution panorama JPEG and satellite PNG, decodes them, resizes
them to the model sizes and converts them to tensors, yielding the same batch layout as
``pipeline.stream`` (uint8 RGB channels-last images, camera pixel, GSD, yaw). For comparisons only.

``decoder="pil"`` decodes and resizes with Pillow as FG2 and CCVPE do (``Image.open(...).convert("RGB")``,
a bilinear resize of the panorama and of the whole satellite tile, as torchvision's ``Resize`` does on
PIL images); ``decoder="opencv"`` is a faster variant (OpenCV, an area resize, the GSD crop of our
satellite stage). Pillow is a bench-only dependency (``pip install .[bench]``).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from pipeline.prepare.sources.vigor import read_vigor
from pipeline.stages.satellite import gsd_crop
from viewbridge import geometry


class RawVigor(Dataset):
    def __init__(self, root: str, pano_hw=(714, 1428), sat_size: int = 630, sat_gsd: float = 0.12,
                 decoder: str = "opencv"):
        self.samples = read_vigor(root).samples
        self.pano_hw, self.sat_size, self.sat_gsd = pano_hw, sat_size, sat_gsd
        self.decoder = decoder

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        return self._pil(self.samples[i]) if self.decoder == "pil" else self._opencv(self.samples[i])

    def _pil(self, s) -> dict:
        from PIL import Image

        pano = Image.open(s.pano_path).convert("RGB").resize((self.pano_hw[1], self.pano_hw[0]), Image.BILINEAR)
        tile = Image.open(s.sat_path).convert("RGB")
        gsd = s.src_gsd * tile.width / self.sat_size  # the whole tile resized: a centred crop at this GSD
        scale, offset = geometry.centred_crop_transform(tile.width, s.src_gsd, self.sat_size, gsd)
        sat = tile.resize((self.sat_size, self.sat_size), Image.BILINEAR)
        return {"key": s.key, "pano": torch.from_numpy(np.asarray(pano).copy()),
                "sat": torch.from_numpy(np.asarray(sat).copy()),
                "cam_xy": torch.tensor([scale * s.cam_x_src + offset, scale * s.cam_y_src + offset],
                                       dtype=torch.float32),
                "gsd": torch.tensor(gsd, dtype=torch.float32), "yaw": torch.tensor(s.yaw)}

    def _opencv(self, s) -> dict:
        pano = cv2.imread(s.pano_path, cv2.IMREAD_COLOR)
        pano = cv2.resize(pano, (self.pano_hw[1], self.pano_hw[0]), interpolation=cv2.INTER_AREA)
        tile = cv2.imread(s.sat_path, cv2.IMREAD_COLOR)
        crop = gsd_crop(tile, s.src_gsd, (s.cam_x_src, s.cam_y_src), self.sat_size, self.sat_gsd)
        return {"key": s.key,  # the stream's layout: channels-last uint8 RGB
                "pano": torch.from_numpy(cv2.cvtColor(pano, cv2.COLOR_BGR2RGB)),
                "sat": torch.from_numpy(cv2.cvtColor(crop.image, cv2.COLOR_BGR2RGB)),
                "cam_xy": torch.tensor([crop.geometry.cam_x, crop.geometry.cam_y], dtype=torch.float32),
                "gsd": torch.tensor(crop.geometry.gsd, dtype=torch.float32), "yaw": torch.tensor(s.yaw)}


def raw_loader(root: str, batch_size: int = 24, num_workers: int = 0, **kw) -> DataLoader:
    return DataLoader(RawVigor(root, **kw), batch_size=batch_size, shuffle=True, num_workers=num_workers)
