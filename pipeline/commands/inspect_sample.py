"""`pipeline inspect`: one sample as a picture a person can check at a glance."""

from __future__ import annotations

import numpy as np

from pipeline.pictures.sample_drawing import compose, draw_cvfm, draw_panorama, draw_satellite
from pipeline.storage.atomic import write_image_atomic
from pipeline.storage.dataset import Dataset, open_dataset, read_sample, stored_images


def read_pictured(source: str | Dataset, key: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """(sample, panorama, satellite crop) of a sample whose images are stored."""
    dataset = open_dataset(source)
    sample = read_sample(dataset, key)
    return sample, *stored_images(sample, dataset)


def inspect_images(source: str | Dataset, key: str, out_png: str) -> dict:
    """Write the picture of one images-stage sample; returns its metadata."""
    sample, pano, sat = read_pictured(source, key)
    meta = sample["json"]
    caption = (f"{key}  cam=({meta['cam_x']:.1f}, {meta['cam_y']:.1f}) px  gsd={meta['gsd']} m/px  "
               f"yaw={meta['yaw']:.1f} deg")
    picture = compose(draw_panorama(pano, meta["yaw"]), [draw_satellite(sat, meta)],
                      caption)
    write_image_atomic(out_png, picture)
    return meta


def inspect_cvfm(source: str | Dataset, key: str, out_png: str, matches_path: str | None = None) -> dict:
    from pipeline.stages.cvfm import decode_field
    from pipeline.storage.match_files import load_predictions

    sample, pano, sat = read_pictured(source, key)
    meta = sample["json"]
    field, valid = decode_field(sample["cvfm.npz"])
    matches = load_predictions(matches_path).get(key) if matches_path else None
    picture = draw_cvfm(pano, sat, field, valid, matches)
    caption = (f"{key}  valid {meta['valid_fraction']:.1%} of depth pixels within {meta['max_distance_m']} m"
               + (f"  {len(matches[0])} matches, green = within 15 px" if matches else ""))
    write_image_atomic(out_png, compose(picture, [], caption))
    return meta
