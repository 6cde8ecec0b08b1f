"""JPEG and PNG headers: the one place their bytes are parsed (signatures, end markers, sizes).

Read without decoding a pixel, so a header that lies about its size costs no decoder memory. Used
by the member read side (a batch slot's shape) and by the source-image reader (quarantine reasons).
"""

from __future__ import annotations

JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
PNG_SIGNATURE, PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
JPEG_FRAME_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def png_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG's IHDR chunk; None without the signature and IHDR."""
    if data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR" or len(data) < 24:
        return None
    return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's start-of-frame, walking the marker segments; None if none."""
    if not data.startswith(JPEG_SOI):
        return None
    pos = 2
    while pos + 9 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in JPEG_FRAME_MARKERS:
            return int.from_bytes(data[pos + 5:pos + 7], "big"), int.from_bytes(data[pos + 7:pos + 9], "big")
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) of a JPEG or PNG, told apart by their signatures; None for anything else."""
    return png_size(data) if data.startswith(PNG_SIGNATURE) else jpeg_size(data)

