"""Every geometric convention of the project, in one place.

Image coordinates are continuous with the origin at the top-left corner of the top-left pixel,
x to the right, y down; pixel (row i, col j) has its centre at (j + 0.5, i + 0.5).
World coordinates are local ENU metres (east, north, up) with the origin at the camera.
Satellite images are north-up. Panoramas are equirectangular; azimuth is measured clockwise
from north and the centre column of an aligned panorama looks north.

Pose convention (used by labels, losses and metrics alike): 2-D points in the satellite metric
frame ``p_sat`` (east, north in metres) map to the ground (camera) frame by
``p_grd = R @ p_sat + t`` with ``R = rotation(yaw)`` and ``t = -R @ c`` where ``c`` is the
camera position in the satellite metric frame and ``yaw`` the camera heading.
"""

from __future__ import annotations

import math

import numpy as np

WEB_MERCATOR_M_PER_PX_Z0 = 156543.03392804097  # metres per pixel at zoom 0, 256-px tiles, equator
VIGOR_ZOOM = 20
VIGOR_TILE_PX = 640
# Metres per pixel of the 640-px VIGOR tiles (FG2, CCVPE and DenseFlow agree; docs/source-formats.md).
VIGOR_GSD = {
    "NewYork": 0.113248,
    "Seattle": 0.100817,
    "SanFrancisco": 0.118141,
    "Chicago": 0.111262,
}
# Grid step of VIGOR's tile centres in degrees (docs/source-formats.md).
VIGOR_LAT_STEP = 0.00032807
VIGOR_LON_STEP = {
    "NewYork": 0.00043301,
    "Chicago": 0.00044059,
    "Seattle": 0.00048644,
    "SanFrancisco": 0.00041500,
}

ArrayLike = np.ndarray | float


# ---------------------------------------------------------------- panoramas
def pano_pixel_to_angles(x: ArrayLike, y: ArrayLike, width: int, height: int, yaw_deg: float = 0.0):
    """Azimuth (deg, clockwise from north) and elevation (deg) of panorama pixel coordinates."""
    azimuth = (np.asarray(x) / width - 0.5) * 360.0 + yaw_deg
    elevation = (0.5 - np.asarray(y) / height) * 180.0
    return azimuth, elevation


def angles_to_pano_pixel(azimuth_deg: ArrayLike, elevation_deg: ArrayLike, width: int,
                         height: int, yaw_deg: float = 0.0):
    """Inverse of :func:`pano_pixel_to_angles`; x is wrapped into [0, width)."""
    rel = wrap_degrees(np.asarray(azimuth_deg) - yaw_deg)  # [-180, 180)
    x = np.mod((rel / 360.0 + 0.5) * width, width)
    y = (0.5 - np.asarray(elevation_deg) / 180.0) * height
    return x, y


def angles_to_ray(azimuth_deg: ArrayLike, elevation_deg: ArrayLike) -> np.ndarray:
    """Unit ENU direction (..., 3) for azimuth/elevation in degrees."""
    az = np.radians(azimuth_deg)
    el = np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1)


def ray_to_angles(enu: np.ndarray):
    """Azimuth and elevation (deg) of ENU direction vectors (..., 3); any length."""
    enu = np.asarray(enu, dtype=np.float64)
    e, n, u = enu[..., 0], enu[..., 1], enu[..., 2]
    return np.degrees(np.arctan2(e, n)), np.degrees(np.arctan2(u, np.hypot(e, n)))


def pano_pixel_to_ray(x: ArrayLike, y: ArrayLike, width: int, height: int,
                      yaw_deg: float = 0.0) -> np.ndarray:
    """Unit ENU ray through panorama pixel coordinates (x, y)."""
    return angles_to_ray(*pano_pixel_to_angles(x, y, width, height, yaw_deg))


def ray_to_pano_pixel(enu: np.ndarray, width: int, height: int, yaw_deg: float = 0.0):
    """Panorama pixel coordinates (x, y) seen along ENU direction(s)."""
    return angles_to_pano_pixel(*ray_to_angles(enu), width, height, yaw_deg)


STORED_PIXEL_DTYPE = np.float32  # pixel coordinates as files store them (match Parquet, dense npz)


def stored_pixel(value: ArrayLike, size: int, wrap: bool = False) -> np.ndarray:
    """Pixel coordinates cast to the stored dtype and kept in ``[0, size)`` in that dtype.

    A float64 value just below ``size`` can round up to ``size`` in float32 (255.99999999999997 ->
    256.0), which lies outside the image and makes ``floor(v)`` index past its end. Panorama
    columns (``wrap``) wrap such a value to 0; other coordinates become the last float32 below ``size``.
    """
    v = np.asarray(value, dtype=STORED_PIXEL_DTYPE)
    top = STORED_PIXEL_DTYPE(size)
    if wrap:
        v = np.where(v >= top, v - top, v)
    return np.minimum(v, np.nextafter(top, STORED_PIXEL_DTYPE(0)))


def wrap_degrees(angle: ArrayLike) -> ArrayLike:
    """Wrap angles to [-180, 180)."""
    return np.mod(np.asarray(angle) + 180.0, 360.0) - 180.0


def angular_error_deg(a: ArrayLike, b: ArrayLike) -> ArrayLike:
    """Absolute yaw difference wrapped to [0, 180]."""
    return np.abs(wrap_degrees(np.asarray(a) - np.asarray(b)))


def roll_columns_for_yaw(yaw_deg: float, width: int) -> int:
    """Integer column roll that turns a panorama of heading ``yaw_deg`` into a north-aligned one.

    ``np.roll(img, s, axis=1)`` (or ``torch.roll``) by +s columns makes the new centre column look
    at azimuth ``yaw - s / width * 360``; so ``s = round(yaw / 360 * width)``.
    """
    return int(round(wrap_degrees(yaw_deg) / 360.0 * width))


def yaw_after_roll(yaw_deg: float, shift: int, width: int) -> float:
    """Heading of a panorama of heading ``yaw_deg`` after rolling it by ``shift`` columns."""
    return float(wrap_degrees(yaw_deg - shift / width * 360.0))


# ---------------------------------------------------------------- satellite images
def enu_to_sat_pixel(east: ArrayLike, north: ArrayLike, x0: float, y0: float, gsd: float):
    """Satellite pixel coordinates of ENU offsets from the point at pixel (x0, y0)."""
    return x0 + np.asarray(east) / gsd, y0 - np.asarray(north) / gsd


def sat_pixel_to_enu(x: ArrayLike, y: ArrayLike, x0: float, y0: float, gsd: float):
    """ENU offsets (east, north) of satellite pixel coordinates from the point at (x0, y0)."""
    return (np.asarray(x) - x0) * gsd, -(np.asarray(y) - y0) * gsd


# ---------------------------------------------------------------- Web Mercator
def mercator_gsd(lat_deg: float, zoom: int = VIGOR_ZOOM) -> float:
    """Ground metres per Web-Mercator pixel (256-px tiles) at a latitude and zoom."""
    return WEB_MERCATOR_M_PER_PX_Z0 * math.cos(math.radians(lat_deg)) / 2**zoom


def latlon_to_mercator_px(lat_deg: ArrayLike, lon_deg: ArrayLike, zoom: int = VIGOR_ZOOM):
    """Global Web-Mercator pixel coordinates (x, y) of lat/lon at a zoom (256-px tiles)."""
    scale = 256.0 * 2**zoom
    phi = np.radians(lat_deg)
    x = scale * (0.5 + np.asarray(lon_deg) / 360.0)
    y = scale * (0.5 - np.log((1 + np.sin(phi)) / (1 - np.sin(phi))) / (4 * math.pi))
    return x, y


def mercator_px_to_latlon(x: ArrayLike, y: ArrayLike, zoom: int = VIGOR_ZOOM):
    """Inverse of :func:`latlon_to_mercator_px`."""
    scale = 256.0 * 2**zoom
    lon = (np.asarray(x) / scale - 0.5) * 360.0
    t = (0.5 - np.asarray(y) / scale) * 2 * math.pi
    lat = np.degrees(2 * np.arctan(np.exp(t)) - math.pi / 2)
    return lat, lon


# ---------------------------------------------------------------- VIGOR labels
def vigor_delta_to_camera_px(d_row: ArrayLike, d_col: ArrayLike, size: float = VIGOR_TILE_PX):
    """Camera pixel (x, y) in a VIGOR tile resized to ``size`` from a label's (d_row, d_col).

    VIGOR's formula on the 640-px tile: ``row = 320 + d_row``, ``col = 320 - d_col``.
    """
    s = size / VIGOR_TILE_PX
    x = (VIGOR_TILE_PX / 2 - np.asarray(d_col)) * s
    y = (VIGOR_TILE_PX / 2 + np.asarray(d_row)) * s
    return x, y


def camera_px_to_vigor_delta(x: ArrayLike, y: ArrayLike, size: float = VIGOR_TILE_PX):
    """Inverse of :func:`vigor_delta_to_camera_px`: (d_row, d_col) of a camera pixel."""
    s = size / VIGOR_TILE_PX
    return np.asarray(y) / s - VIGOR_TILE_PX / 2, VIGOR_TILE_PX / 2 - np.asarray(x) / s


def mercator_delta(cam_lat: float, cam_lon: float, tile_lat: float, tile_lon: float,
                   zoom: int = VIGOR_ZOOM):
    """VIGOR label deltas (d_row, d_col) of a camera in the tile centred at (tile_lat, tile_lon)."""
    cx, cy = latlon_to_mercator_px(cam_lat, cam_lon, zoom)
    tx, ty = latlon_to_mercator_px(tile_lat, tile_lon, zoom)
    return float(cy - ty), float(tx - cx)


# ---------------------------------------------------------------- resampling a centred crop
def centred_crop_transform(src_size: float, src_gsd: float, dst_size: float, dst_gsd: float):
    """Affine (scale, offset) mapping source-image x to crop x for a crop centred on the source.

    Both images share their centre; ``x_dst = scale * x_src + offset``. The same holds for y.
    """
    scale = src_gsd / dst_gsd
    return scale, dst_size / 2 - scale * src_size / 2


def shifted_crop_transform(src_size: float, src_gsd: float, dst_size: float, dst_gsd: float,
                           shift_px: tuple[float, float]):
    """(scale, offset_x, offset_y) of a crop whose content is the source moved by ``shift_px``.

    Slice-Loc's DReSS-D protocol: the tile is translated by ``shift_px`` source pixels (content
    moves by +shift) before a centred crop, so the crop's centre sees source point
    ``(src_size / 2 - shift_x, src_size / 2 - shift_y)`` and ``x_dst = scale * x_src + offset_x``.
    """
    scale, offset = centred_crop_transform(src_size, src_gsd, dst_size, dst_gsd)
    return scale, offset + scale * shift_px[0], offset + scale * shift_px[1]


# ---------------------------------------------------------------- pose
def rotation(yaw_deg: ArrayLike) -> np.ndarray:
    """2-D rotation (..., 2, 2) taking satellite-frame (east, north) into the camera frame."""
    a = np.radians(yaw_deg)
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def pose_from_camera(camera_en: np.ndarray, yaw_deg: ArrayLike):
    """(R, t) with ``p_grd = R p_sat + t`` for a camera at ``camera_en`` with heading yaw."""
    r = rotation(yaw_deg)
    t = -np.einsum("...ij,...j->...i", r, np.asarray(camera_en, dtype=np.float64))
    return r, t


def camera_from_pose(r: np.ndarray, t: np.ndarray):
    """Camera position in the satellite frame and yaw (deg) from (R, t)."""
    camera = -np.einsum("...ji,...j->...i", r, t)
    yaw = np.degrees(np.arctan2(r[..., 1, 0], r[..., 0, 0]))
    return camera, yaw


# ---------------------------------------------------------------- BEV grid
def bev_grid(n: int = 41, extent_m: float = 71.0) -> np.ndarray:
    """Cell centres (n, n, 2) as (east, north) metres; row 0 is north, column 0 is west.

    The n points span the extent edge to edge: spacing ``extent_m / (n - 1)``.
    """
    axis = np.linspace(-extent_m / 2, extent_m / 2, n)
    east, north = np.meshgrid(axis, axis[::-1])
    return np.stack([east, north], axis=-1)


# ---------------------------------------------------------------- geo boxes (DReSS-D tiles)
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def metres_per_degree(lat_deg: float) -> tuple[float, float]:
    """Ground metres per degree of longitude and of latitude at a latitude (WGS-84 ellipsoid)."""
    phi = math.radians(lat_deg)
    w = 1 - WGS84_E2 * math.sin(phi) ** 2
    prime_vertical = WGS84_A / math.sqrt(w)
    meridional = WGS84_A * (1 - WGS84_E2) / w**1.5
    return math.radians(1) * prime_vertical * math.cos(phi), math.radians(1) * meridional


def box_gsd(tl_lon: float, tl_lat: float, br_lon: float, br_lat: float, width: int,
            height: int) -> tuple[float, float]:
    """Metres per pixel (east, north) of a north-up image spanning the corner box."""
    m_lon, m_lat = metres_per_degree((tl_lat + br_lat) / 2)
    return abs(br_lon - tl_lon) * m_lon / width, abs(tl_lat - br_lat) * m_lat / height


def lonlat_to_box_pixel(lon: ArrayLike, lat: ArrayLike, tl_lon: float, tl_lat: float, br_lon: float,
                        br_lat: float, width: int, height: int):
    """Pixel coordinates in a north-up image whose corners are (tl, br): a linear map."""
    x = (np.asarray(lon) - tl_lon) / (br_lon - tl_lon) * width
    y = (np.asarray(lat) - tl_lat) / (br_lat - tl_lat) * height
    return x, y


# ---------------------------------------------------------------- ground pixels -> satellite
def pano_points(x: ArrayLike, y: ArrayLike, range_m: ArrayLike, width: int, height: int,
                yaw_deg: float = 0.0) -> np.ndarray:
    """ENU points (..., 3), camera at the origin, of panorama pixels with ray ranges (metres)."""
    return pano_pixel_to_ray(x, y, width, height, yaw_deg) * np.asarray(range_m)[..., None]


def pano_to_sat(x: ArrayLike, y: ArrayLike, range_m: ArrayLike, pano_wh: tuple[int, int],
                cam_xy: tuple[float, float], gsd: float, yaw_deg: float = 0.0):
    """Satellite pixel (x, y) and horizontal distance (m) of panorama pixels with known range."""
    p = pano_points(x, y, range_m, pano_wh[0], pano_wh[1], yaw_deg)
    sx, sy = enu_to_sat_pixel(p[..., 0], p[..., 1], cam_xy[0], cam_xy[1], gsd)
    return sx, sy, np.hypot(p[..., 0], p[..., 1])
