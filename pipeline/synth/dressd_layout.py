"""Write a synthetic world in DReSS-D's layout (Slice-Loc; docs/source-formats.md).

Per camera: a 2048 x 1024 north-aligned panorama, its depth map at 1/4 resolution encoded as
DReSS-D encodes it (8-bit JPEG, metres / 0.2, 255 = no hit; so quantisation and JPEG noise are
real), and a 1280 x 1280 zoom-20 satellite tile centred on the camera with its ``tl_pos.txt``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.storage.depth import encode_dressd
from pipeline.storage.output_guard import claim_output
from pipeline.synth.city import build_city, street_positions
from pipeline.synth.common import SCENES, panoid, run_pool, save_scene, write_lines
from pipeline.synth.render import render_ortho, render_panorama
from pipeline.synth.world import WorldFrame
from viewbridge import geometry

CITY_ORIGINS = {"Sydney": (-33.8688, 151.2093), "Chicago": (41.8781, -87.6298),
                "Johannesburg": (-26.2041, 28.0473), "Tokyo": (35.6762, 139.6503),
                "Rio": (-22.9068, -43.1729), "London": (51.5074, -0.1278)}
PANO_W, PANO_H, TILE, ZOOM = 2048, 1024, 1280, 20


def _render(job) -> None:
    city, frame, cam, folder = job
    scene = SCENES[city]
    pano = render_panorama(scene, cam["east"], cam["north"], cam["height"], PANO_W, PANO_H)
    cv2.imwrite(str(folder / "panorama" / cam["file"]), pano.image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    depth = render_panorama(scene, cam["east"], cam["north"], cam["height"], PANO_W // 4, PANO_H // 4)
    (folder / "depth" / "North" / cam["depth_file"]).write_bytes(encode_dressd(depth.range_m))
    east, north = frame.tile_pixel_grid(cam["lat"], cam["lon"], TILE)
    sat_dir = folder / "sat_img" / cam["panoid"]
    sat_dir.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(sat_dir / "satellite.jpg"), render_ortho(scene, east, north),
                [cv2.IMWRITE_JPEG_QUALITY, 95])
    cx, cy = geometry.latlon_to_mercator_px(cam["lat"], cam["lon"], ZOOM)
    tl_lat, tl_lon = geometry.mercator_px_to_latlon(cx - TILE / 2, cy - TILE / 2, ZOOM)
    br_lat, br_lon = geometry.mercator_px_to_latlon(cx + TILE / 2, cy + TILE / 2, ZOOM)
    corners = (float(tl_lon), float(tl_lat), float(br_lon), float(br_lat))
    (sat_dir / "tl_pos.txt").write_text("{!r} {!r}\n{!r} {!r}\n".format(*corners))


def write_dressd_world(out: str | Path, panoramas: int = 100, seed: int = 0, workers: int = 2,
                       cities: tuple[str, ...] = tuple(CITY_ORIGINS)) -> dict:
    """Render a DReSS-D-layout world with ``panoramas`` cameras spread over ``cities``."""
    out = Path(out)
    claim_output(out, "synth")  # never over someone else's root (a real download's label files)
    truth = {"layout": "dressd", "seed": seed, "cities": {}, "panoramas": []}
    jobs = []
    per_city = np.array_split(np.arange(panoramas), len(cities))
    for c_idx, city in enumerate(cities):
        rng = np.random.default_rng([seed, 100 + c_idx])
        count = len(per_city[c_idx])
        frame = WorldFrame(*CITY_ORIGINS[city], zoom=ZOOM)
        half = 20.0 + 6.0 * np.sqrt(max(count, 1))
        scene = build_city(rng, (-half - 110, half + 110, -half - 110, half + 110))
        SCENES[city] = scene
        folder = out / city
        for sub in ("panorama", "depth/North", "sat_img"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        lines = []
        for east, north in street_positions(rng, scene, (-half, half, -half, half), count):
            lat, lon = (round(float(v), 6) for v in frame.to_latlon(east, north))
            e, n = frame.to_enu(lat, lon)
            cam = {"city": city, "panoid": panoid(rng), "lat": lat, "lon": lon, "east": float(e),
                   "north": float(n), "height": round(float(rng.uniform(2.0, 3.0)), 2), "yaw": 0.0}
            cam["file"] = f"{city},{cam['panoid']},{lat:.6f},{lon:.6f},{cam['height']},2019.jpg"
            cam["depth_file"] = cam["file"][: -len(".jpg")] + ".depthmap.jpg"
            rands = rng.uniform(-1, 1, 3)
            lines.append(f"{cam['file']} {rands[0]:.6f} {rands[1]:.6f} {rands[2]:.6f}")
            truth["panoramas"].append(cam)
            jobs.append((_render, (city, frame, cam, folder)))
        order = rng.permutation(len(lines))
        split = out / "split_slice_loc" / city
        half_n = len(lines) // 2
        write_lines(split / "same_area_balanced_train.txt", [lines[i] for i in sorted(order[:half_n])])
        write_lines(split / "same_area_balanced_test.txt", [lines[i] for i in sorted(order[half_n:])])
        write_lines(split / "pano_label_balanced.txt", lines)
        truth["cities"][city] = {"lat0": frame.lat0, "lon0": frame.lon0, "zoom": ZOOM}
        save_scene(out, city, scene)
    run_pool(jobs, workers)
    (out / "_synth" / "truth.json").write_text(json.dumps(truth, indent=1))
    return {"panoramas": len(jobs), "satellite": len(jobs), "cities": list(cities)}
