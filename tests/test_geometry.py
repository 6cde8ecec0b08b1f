"""Conventions pinned against facts (docs/source-formats.md, docs/data-format.md)."""

import math

import numpy as np
import pytest

from viewbridge import geometry as g

W, H = 2048, 1024


def test_centre_column_is_north_and_quarters_are_compass_points():
    for x, az in [(W / 2, 0.0), (3 * W / 4, 90.0), (W / 4, -90.0), (0.0, -180.0)]:
        azimuth, elevation = g.pano_pixel_to_angles(x, H / 2, W, H)
        assert azimuth == pytest.approx(az)
        assert elevation == pytest.approx(0.0)
    east = g.pano_pixel_to_ray(3 * W / 4, H / 2, W, H)
    np.testing.assert_allclose(east, [1, 0, 0], atol=1e-12)
    north = g.pano_pixel_to_ray(W / 2, H / 2, W, H)
    np.testing.assert_allclose(north, [0, 1, 0], atol=1e-12)
    zenith = g.pano_pixel_to_ray(W / 2, 0, W, H)
    np.testing.assert_allclose(zenith, [0, 0, 1], atol=1e-12)


def test_pano_round_trip_exact():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, W, 1000)
    y = rng.uniform(1, H - 1, 1000)
    for yaw in (0.0, 37.5, -170.0):
        ray = g.pano_pixel_to_ray(x, y, W, H, yaw)
        x2, y2 = g.ray_to_pano_pixel(ray * 7.3, W, H, yaw)
        np.testing.assert_allclose(x2, x, atol=1e-6)
        np.testing.assert_allclose(y2, y, atol=1e-6)


def test_roll_matches_reference_fact():
    # torch.roll by +s columns makes the new centre column look at azimuth -s/W*360.
    s = 100
    assert g.yaw_after_roll(0.0, s, W) == pytest.approx(-s / W * 360)
    for yaw in (-179.0, -45.0, 0.0, 12.3, 90.0):
        shift = g.roll_columns_for_yaw(yaw, W)
        assert abs(g.yaw_after_roll(yaw, shift, W)) <= 360 / W / 2 + 1e-9
    # Rolling the image content agrees with the angle formula.
    img = np.arange(W)[None, :].repeat(2, 0)
    rolled = np.roll(img, s, axis=1)
    centre_src_col = rolled[0, W // 2]
    az_of_src, _ = g.pano_pixel_to_angles(centre_src_col + 0.5, 0, W, H)
    assert az_of_src == pytest.approx(-s / W * 360 + 0.5 / W * 360)


@pytest.mark.parametrize("city", sorted(g.VIGOR_GSD))
def test_vigor_gsd_equals_web_mercator_at_city_latitude(city):
    lat = {"NewYork": 40.71, "Seattle": 47.61, "SanFrancisco": 37.77, "Chicago": 41.88}[city]
    assert g.mercator_gsd(lat) == pytest.approx(g.VIGOR_GSD[city], rel=2e-3)


def test_mercator_round_trip_and_known_value():
    lat, lon = 41.854423, -87.682638
    x, y = g.latlon_to_mercator_px(lat, lon)
    lat2, lon2 = g.mercator_px_to_latlon(x, y)
    assert lat2 == pytest.approx(lat, abs=1e-9) and lon2 == pytest.approx(lon, abs=1e-9)
    assert g.latlon_to_mercator_px(0.0, 0.0) == (128 * 2**20, 128 * 2**20)
    # One pixel east at zoom 20 is mercator_gsd metres on the ground.
    x1, _ = g.latlon_to_mercator_px(lat, lon + 360 / (256 * 2**20))
    assert x1 - x == pytest.approx(1.0)


def test_vigor_label_formula_reference_example():
    # Chicago corrected train line 1 (docs/source-formats.md): positive deltas -71, -141.
    x, y = g.vigor_delta_to_camera_px(-71.0, -141.0)
    assert (x, y) == (320 + 141.0, 320 - 71.0)
    x, y = g.vigor_delta_to_camera_px(-71.0, -141.0, size=320)
    assert (x, y) == ((320 + 141.0) / 2, (320 - 71.0) / 2)
    d_row, d_col = g.camera_px_to_vigor_delta(x, y, size=320)
    assert (d_row, d_col) == (-71.0, -141.0)


def test_reference_label_agrees_with_web_mercator():
    # The same example: deltas from Web Mercator agree with the corrected label within 2 px.
    d_row, d_col = g.mercator_delta(41.854423, -87.682638, 41.8543505796211, -87.68282621216503)
    assert d_row == pytest.approx(-71.0, abs=2) and d_col == pytest.approx(-141.0, abs=2)


def test_enu_sat_round_trip_and_north_up():
    x, y = g.enu_to_sat_pixel(3.0, 4.0, 320, 320, 0.1)
    assert (x, y) == pytest.approx((350.0, 280.0))  # east is +x, north is -y
    e, n = g.sat_pixel_to_enu(x, y, 320, 320, 0.1)
    assert (e, n) == pytest.approx((3.0, 4.0), abs=1e-9)


@pytest.mark.parametrize("yaw", np.linspace(-180, 180, 25))
def test_pose_convention_full_circle(yaw):
    c = np.array([4.0, -7.5])
    r, t = g.pose_from_camera(c, yaw)
    # t = -R c, not -c (docs/source-formats.md): the camera maps to the ground-frame origin.
    np.testing.assert_allclose(r @ c + t, 0, atol=1e-12)
    # A point straight ahead of the camera (azimuth = yaw) lies on the ground frame's +y axis.
    ahead = c + 10 * np.array([math.sin(math.radians(yaw)), math.cos(math.radians(yaw))])
    np.testing.assert_allclose(r @ ahead + t, [0, 10], atol=1e-9)
    c2, yaw2 = g.camera_from_pose(r, t)
    np.testing.assert_allclose(c2, c, atol=1e-12)
    assert g.angular_error_deg(yaw2, yaw) < 1e-9


def test_bev_grid_layout():
    grid = g.bev_grid(41, 71.0)
    assert grid.shape == (41, 41, 2)
    assert grid[0, 0].tolist() == [-35.5, 35.5]  # row 0 north, column 0 west
    assert grid[-1, -1].tolist() == [35.5, -35.5]
    assert grid[20, 20].tolist() == [0.0, 0.0]
    assert grid[0, 1, 0] - grid[0, 0, 0] == pytest.approx(71 / 40)


def test_centred_crop_keeps_centre():
    scale, offset = g.centred_crop_transform(640, 0.111262, 630, 0.12)
    assert scale * 320 + offset == pytest.approx(315)
    assert scale == pytest.approx(0.111262 / 0.12)


def test_shifted_crop_moves_content_by_the_shift():
    # Slice-Loc: content moves by +shift, so the tile centre (the camera) lands shift * scale
    # east / south of the crop centre; no shift is the centred crop.
    scale, ox, oy = g.shifted_crop_transform(1280, 0.124, 630, 0.12, (100.0, -40.0))
    assert scale * 640 + ox == pytest.approx(315 + 100 * 0.124 / 0.12)
    assert scale * 640 + oy == pytest.approx(315 - 40 * 0.124 / 0.12)
    assert g.shifted_crop_transform(1280, 0.124, 630, 0.12, (0, 0))[1] == pytest.approx(
        g.centred_crop_transform(1280, 0.124, 630, 0.12)[1])


def test_box_gsd_matches_web_mercator_tile():
    # A zoom-19 Mercator tile of 1280 px around Sydney: GSD from its corners = Mercator's.
    lat, lon, size, zoom = -33.8688, 151.2093, 1280, 19
    cx, cy = g.latlon_to_mercator_px(lat, lon, zoom)
    tl_lat, tl_lon = g.mercator_px_to_latlon(cx - size / 2, cy - size / 2, zoom)
    br_lat, br_lon = g.mercator_px_to_latlon(cx + size / 2, cy + size / 2, zoom)
    gx, gy = g.box_gsd(tl_lon, tl_lat, br_lon, br_lat, size, size)
    assert gx == pytest.approx(g.mercator_gsd(lat, zoom), rel=4e-3)
    assert gy == pytest.approx(gx, rel=1e-2)  # ellipsoid: north and east radii differ
    x, y = g.lonlat_to_box_pixel(lon, lat, tl_lon, tl_lat, br_lon, br_lat, size, size)
    assert (x, y) == pytest.approx((640, 640), abs=0.5)


def test_pano_to_sat_projection_facts():
    # A point 10 m away due east at the horizon lands 10/gsd px right of the camera.
    sx, sy, dist = g.pano_to_sat(3 * W / 4, H / 2, 10.0, (W, H), (320, 320), 0.1)
    assert (sx, sy, dist) == pytest.approx((420, 320, 10))
    # Due north, 45 deg below the horizon, range 2*sqrt(2): 2 m north.
    sx, sy, dist = g.pano_to_sat(W / 2, 3 * H / 4, 2 * math.sqrt(2), (W, H), (320, 320), 0.1)
    assert (sx, sy, dist) == pytest.approx((320, 300, 2))


def test_stored_pixels_stay_inside_the_image_in_float32():
    """float64 values a hair below the size round up to it in float32: kept inside, columns wrapped."""
    below = np.nextafter(256.0, 0.0)
    assert np.float32(below) == 256.0  # the trap
    y = g.stored_pixel([below, 256.0, 0.0, 17.25], 256)
    assert y.dtype == np.float32 and (y < 256).all() and y[0] == y[1] == np.nextafter(np.float32(256), np.float32(0))
    assert y[3] == 17.25
    x = g.stored_pixel([np.nextafter(512.0, 0.0), 3.5], 512, wrap=True)
    assert list(x) == [0.0, 3.5]
