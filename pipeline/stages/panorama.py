"""The aligned panorama: north at the centre column, at the model size."""

from __future__ import annotations

import cv2
import numpy as np

from viewbridge import geometry


def align_panorama(image: np.ndarray, yaw_deg: float, size_hw: tuple[int, int]):
    """Roll a panorama of heading ``yaw_deg`` to north-aligned, then resize (area interpolation).

    Returns the image and its remaining heading (the sub-column part of the yaw, degrees).
    """
    shift = geometry.roll_columns_for_yaw(yaw_deg, image.shape[1])
    if shift:
        image = np.roll(image, shift, axis=1)
    residual = residual_yaw(yaw_deg, image.shape[1])
    if image.shape[:2] != tuple(size_hw):
        image = cv2.resize(image, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_AREA)
    return image, residual


def residual_yaw(yaw_deg: float, width: int) -> float:
    """Heading (deg) left in the aligned panorama after the whole-column roll of a ``width`` px source."""
    return geometry.yaw_after_roll(yaw_deg, geometry.roll_columns_for_yaw(yaw_deg, width), width)
