"""VIGOR's satellite tiles as a grid: each tile's centre from its name, and the neighbours a crop
reaches into (``sat.fill: mosaic``).

A tile ``satellite_<lat>_<lon>.png`` is 640 px at zoom 20 centred on its name's coordinates, and one
tile pixel is one zoom-20 Web-Mercator pixel (VIGOR's label formula), so a neighbour's pixels sit at
the positive tile's pixels minus the two centres' Mercator offset.
"""

from __future__ import annotations

import math
from collections import defaultdict

from viewbridge import geometry


def tile_centre(name: str) -> tuple[float, float] | None:
    """(lat, lon) of a tile's file name, or None for a name that is not a VIGOR tile."""
    if not (name.startswith("satellite_") and name.endswith(".png")):
        return None
    parts = name[len("satellite_"):-len(".png")].split("_")
    if len(parts) != 2:
        return None
    try:
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        return None
    return (lat, lon) if math.isfinite(lat) and math.isfinite(lon) and abs(lat) < 85 and abs(lon) <= 180 else None


class TileGrid:
    """One city's tiles, hashed by position so a crop's neighbours are found without a scan."""

    def __init__(self, names, tile_px: int = geometry.VIGOR_TILE_PX):
        self.tile_px = tile_px
        self.centres: dict[str, tuple[float, float]] = {}
        self.cells: dict[tuple[int, int], list[str]] = defaultdict(list)
        for name in names:
            latlon = tile_centre(name)
            if latlon is None:
                continue
            x, y = geometry.latlon_to_mercator_px(*latlon)
            self.centres[name] = (float(x), float(y))
            self.cells[self._cell(x, y)].append(name)

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        return int(x // self.tile_px), int(y // self.tile_px)

    def neighbours(self, name: str, reach_px: float) -> list[tuple[str, float, float]]:
        """Tiles other than ``name`` that overlap the square of half-side ``reach_px`` tile pixels
        about ``name``'s centre: (name, dx, dy) with the offset of their centre in tile pixels
        (east, south), nearest first (ties by name)."""
        if name not in self.centres:
            return []
        x, y = self.centres[name]
        limit = reach_px + self.tile_px / 2
        cx, cy = self._cell(x, y)
        ring = int(math.ceil(limit / self.tile_px))
        found = []
        for i in range(cx - ring, cx + ring + 1):
            for j in range(cy - ring, cy + ring + 1):
                for other in self.cells.get((i, j), ()):
                    ox, oy = self.centres[other]
                    dx, dy = ox - x, oy - y
                    if other != name and abs(dx) < limit and abs(dy) < limit:
                        found.append((other, dx, dy))
        return sorted(found, key=lambda t: (t[1] ** 2 + t[2] ** 2, t[0]))
