"""Where a synthetic city sits on Earth: a local metric plane tied to Web Mercator.

World metres are defined from zoom-20 Web-Mercator pixels of the city origin:
``east = (X - X0) * gsd0`` and ``north = -(Y - Y0) * gsd0`` with ``gsd0`` the Mercator resolution
at the origin latitude, so satellite tiles render exactly and lat/lon round-trip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from viewbridge import geometry

# Origins chosen so that Web Mercator at the latitude reproduces each city's VIGOR GSD.
VIGOR_CITY_LON = {"NewYork": -73.95, "Seattle": -122.33, "SanFrancisco": -122.43,
                  "Chicago": -87.66}


def latitude_for_gsd(gsd: float, zoom: int = geometry.VIGOR_ZOOM) -> float:
    """The latitude at which Web Mercator at ``zoom`` has the given ground resolution."""
    return math.degrees(math.acos(gsd * 2**zoom / geometry.WEB_MERCATOR_M_PER_PX_Z0))


@dataclass(frozen=True)
class WorldFrame:
    """A city's local metric plane."""

    lat0: float
    lon0: float
    zoom: int = geometry.VIGOR_ZOOM

    @property
    def gsd0(self) -> float:
        return geometry.mercator_gsd(self.lat0, self.zoom)

    @property
    def origin_px(self):
        return geometry.latlon_to_mercator_px(self.lat0, self.lon0, self.zoom)

    def to_latlon(self, east, north):
        x0, y0 = self.origin_px
        return geometry.mercator_px_to_latlon(x0 + np.asarray(east) / self.gsd0,
                                              y0 - np.asarray(north) / self.gsd0, self.zoom)

    def to_enu(self, lat, lon):
        x, y = geometry.latlon_to_mercator_px(lat, lon, self.zoom)
        x0, y0 = self.origin_px
        return (x - x0) * self.gsd0, -(y - y0) * self.gsd0

    def tile_pixel_grid(self, tile_lat: float, tile_lon: float, size: int = 640):
        """World (east, north) of every pixel centre of a north-up Mercator tile (size x size)."""
        cx, cy = geometry.latlon_to_mercator_px(tile_lat, tile_lon, self.zoom)
        x0, y0 = self.origin_px
        offs = np.arange(size) + 0.5 - size / 2
        east = (cx + offs - x0) * self.gsd0
        north = -(cy + offs - y0) * self.gsd0
        return np.meshgrid(east, north)
