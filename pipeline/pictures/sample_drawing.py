"""Pictures of one sample for a person to check: the panorama with its compass, the crop with the
camera, its heading and the valid box, a CVFM pair with its correspondences (``inspect``, ``report``)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from viewbridge import geometry

COMPASS = {"N": 0.0, "E": 90.0, "S": 180.0, "W": -90.0}
YELLOW, RED, GREEN, WHITE = (0, 255, 255), (0, 0, 255), (0, 200, 0), (255, 255, 255)


def draw_panorama(pano: np.ndarray, yaw: float) -> np.ndarray:
    """The panorama with N/E/S/W marked where those azimuths fall."""
    out = pano.copy()
    h, w = out.shape[:2]
    for label, az in COMPASS.items():
        x, _ = geometry.angles_to_pano_pixel(az, 0.0, w, h, yaw)
        xi = int(x)
        cv2.line(out, (xi, 0), (xi, h - 1), RED if label == "N" else YELLOW, 2)
        cv2.putText(out, label, (min(xi + 4, w - 30), 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0,
                    RED if label == "N" else YELLOW, 2, cv2.LINE_AA)
    cv2.line(out, (0, h // 2), (w - 1, h // 2), WHITE, 1)  # horizon
    return out


def draw_satellite(sat: np.ndarray, meta: dict) -> np.ndarray:
    """The crop with the camera, its heading, the valid box and a north arrow."""
    out = sat.copy()
    s = out.shape[0]
    x0, y0, x1, y1 = (meta[f"sat_valid_{k}"] for k in ("x0", "y0", "x1", "y1"))
    cv2.rectangle(out, (int(x0), int(y0)), (int(x1) - 1, int(y1) - 1), WHITE, 1)
    cam = (int(round(meta["cam_x"] - 0.5)), int(round(meta["cam_y"] - 0.5)))
    cv2.circle(out, cam, max(s // 60, 4), RED, -1)
    heading = math.radians(meta["yaw"])
    tip = (int(cam[0] + s / 8 * math.sin(heading)), int(cam[1] - s / 8 * math.cos(heading)))
    cv2.arrowedLine(out, cam, tip, RED, 2, tipLength=0.3)
    cv2.arrowedLine(out, (s - 30, 60), (s - 30, 15), WHITE, 3, tipLength=0.4)
    cv2.putText(out, "N", (s - 38, 80), cv2.FONT_HERSHEY_SIMPLEX, 0.7, WHITE, 2, cv2.LINE_AA)
    return out


def compose(panel_top: np.ndarray, panels: list[np.ndarray], caption: str) -> np.ndarray:
    """Stack a wide panel over a row of square panels, with a caption line."""
    width = max(panel_top.shape[1], sum(p.shape[1] for p in panels))
    rows = [np.pad(panel_top, ((0, 0), (0, width - panel_top.shape[1]), (0, 0)))]
    row = np.concatenate(panels, axis=1) if panels else np.zeros((0, width, 3), np.uint8)
    rows.append(np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0))))
    bar = np.full((36, width, 3), 32, np.uint8)
    cv2.putText(bar, caption, (8, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    return np.concatenate([bar] + rows, axis=0)


def projection_colours(h: int, w: int) -> np.ndarray:
    """A colour per depth pixel: hue from the panorama column, brightness from the row."""
    hue = np.tile((np.arange(w) * 180 // w).astype(np.uint8), (h, 1))
    val = np.tile(np.linspace(255, 120, h).astype(np.uint8)[:, None], (1, w))
    hsv = np.stack([hue, np.full_like(hue, 255), val], -1)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def draw_cvfm(pano: np.ndarray, sat: np.ndarray, field: np.ndarray, valid: np.ndarray,
              matches: tuple[np.ndarray, np.ndarray] | None = None, threshold_px: float = 15.0):
    """Panorama over satellite: the valid ground pixels and where they land, in the same colours;
    with matches, a green (correct within ``threshold_px``) or red line per match."""
    from pipeline.stages.cvfm import depth_grid
    from viewbridge.metrics import ground_truth_at

    h, w = valid.shape
    colours = projection_colours(h, w)
    gx, gy = depth_grid(h, w, (pano.shape[1], pano.shape[0]))
    top, bottom = pano.copy(), sat.copy()
    overlay_top, overlay_bottom = top.copy(), bottom.copy()
    for (i, j) in zip(*np.nonzero(valid), strict=True):
        c = tuple(int(v) for v in colours[i, j])
        cv2.circle(overlay_top, (int(gx[i, j]), int(gy[i, j])), 1, c, -1)
        cv2.circle(overlay_bottom, (int(field[i, j, 0]), int(field[i, j, 1])), 1, c, -1)
    top = cv2.addWeighted(overlay_top, 0.6, top, 0.4, 0)
    bottom = cv2.addWeighted(overlay_bottom, 0.6, bottom, 0.4, 0)
    width = max(top.shape[1], bottom.shape[1])
    canvas = np.zeros((top.shape[0] + bottom.shape[0], width, 3), np.uint8)
    canvas[: top.shape[0], : top.shape[1]] = top
    canvas[top.shape[0]:, : bottom.shape[1]] = bottom
    if matches is not None:
        grd, sat_xy = matches
        gt, ok = ground_truth_at(grd, field, valid, (pano.shape[1], pano.shape[0]))
        good = ok & (np.linalg.norm(sat_xy - gt, axis=1) <= threshold_px)
        for (a, b), (c, d), g in zip(grd, sat_xy, good, strict=True):
            cv2.line(canvas, (int(a), int(b)), (int(c), int(d) + top.shape[0]), GREEN if g else RED, 1,
                     cv2.LINE_AA)
    return canvas
