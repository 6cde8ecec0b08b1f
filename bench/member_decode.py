"""Per-member cost of the members table against the bare library call it wraps (one core).

`decode_member` looks the format up by extension and checks what the bytes hold (no pickles, a
read-only view over the bytes); `image_shape` walks the JPEG markers. The floor is the library call
alone: ``np.frombuffer`` at the header's offset, ``json.loads``, simplejpeg's header reader.
"""

from __future__ import annotations

import io
import json
import timeit

import cv2
import numpy as np
import simplejpeg

from pipeline.storage.members import decode_member, image_shape


def per_call_us(fn, number: int = 20000) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def main() -> None:
    buf = io.BytesIO()
    np.save(buf, np.zeros((16, 32, 384), np.float16))  # ViT-S tokens of a 224 x 448 panorama
    npy = buf.getvalue()
    offset = len(npy) - 16 * 32 * 384 * 2
    jpg = cv2.imencode(".jpg", np.zeros((256, 512, 3), np.uint8))[1].tobytes()
    meta = json.dumps({"key": "Chicago_x", "yaw": 12.5, "cam_x": 315.0, "cam_y": 315.0, "gsd": 0.12}).encode()
    rows = [
        ("npy (features)", lambda: decode_member("grd_dino.npy", npy),
         lambda: np.frombuffer(npy, np.float16, offset=offset).reshape(16, 32, 384)),
        ("json (meta)", lambda: decode_member("json", meta), lambda: json.loads(meta)),
        ("jpg header", lambda: image_shape("pano.jpg", jpg), lambda: simplejpeg.decode_jpeg_header(jpg)),
    ]
    print(f"{'member':<16} {'ours us':>8} {'floor us':>9} {'ratio':>6}")
    for name, ours, floor in rows:
        a, b = per_call_us(ours), per_call_us(floor)
        print(f"{name:<16} {a:8.2f} {b:9.2f} {a / b:6.2f}")


if __name__ == "__main__":
    main()
