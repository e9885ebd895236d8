"""Geometry conventions, round trips and hand-computed rooms."""

from __future__ import annotations

import numpy as np
import pytest

from u2rle import geometry as g

SQUARE = np.array([[-2.0, -1.0], [3.0, -1.0], [3.0, 4.0], [-2.0, 4.0]])  # CCW, camera inside


def assert_same_cycle(actual, expected, atol=1e-12):
    """Equal as closed polygons: the same vertices in the same cyclic order."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual, expected)
    for k in range(len(expected)):
        if np.allclose(np.roll(actual, k, axis=0), expected, atol=atol, rtol=0):
            return
    raise AssertionError(f"not the same cycle:\n{actual}\nvs\n{expected}")


# ---- conventions ---------------------------------------------------------------------
def test_column_centre_convention():
    w = 8
    lons = g.column_lons(w)
    # first column centre is half a column right of -pi; centre columns straddle 0
    assert lons[0] == pytest.approx(-np.pi + np.pi / w)
    assert lons[w // 2 - 1] == pytest.approx(-np.pi / w)
    assert lons[w // 2] == pytest.approx(np.pi / w)
    np.testing.assert_allclose(np.diff(lons), 2 * np.pi / w)


def test_latitude_positive_up():
    h = 4
    lats = g.row_to_lat(np.arange(h), h)
    np.testing.assert_allclose(lats, [3 * np.pi / 8, np.pi / 8, -np.pi / 8, -3 * np.pi / 8])
    assert g.row_to_lat(h / 2 - 0.5, h) == pytest.approx(0.0)  # the horizon


@pytest.mark.parametrize("width", [64, 1024])
def test_pixel_angle_round_trips(width):
    c = np.linspace(-0.5, width - 0.5, 97)
    np.testing.assert_allclose(g.lon_to_col(g.col_to_lon(c, width), width), c, atol=1e-9)
    r = np.linspace(-0.5, width / 2 - 0.5, 51)
    np.testing.assert_allclose(g.lat_to_row(g.row_to_lat(r, width // 2), width // 2), r, atol=1e-9)


def test_direction_frame_is_zind():
    # image centre looks along +y; longitude +90 deg (right of centre) looks along -x
    np.testing.assert_allclose(g.lon_to_dir(0.0), [0, 1], atol=1e-15)
    np.testing.assert_allclose(g.lon_to_dir(np.pi / 2), [-1, 0], atol=1e-15)
    pts = np.array([[0.3, 2.0], [-1.5, -0.2], [4.0, 0.0]])
    lon = g.xy_to_lon(pts)
    np.testing.assert_allclose(lon, np.arctan2(-pts[:, 0], pts[:, 1]))
    np.testing.assert_allclose(g.lon_to_dir(lon) * np.linalg.norm(pts, axis=1)[:, None], pts, atol=1e-12)


# ---- boundary <-> depth --------------------------------------------------------------
def test_floor_depth_known_values_and_round_trip():
    assert g.floor_lat_to_depth(-np.pi / 4, 1.6) == pytest.approx(1.6)
    assert g.floor_lat_to_depth(-np.arctan(1.6 / 4.0), 1.6) == pytest.approx(4.0)
    d = np.array([0.3, 1.0, 2.5, 7.0, 15.0])
    np.testing.assert_allclose(g.floor_lat_to_depth(g.depth_to_floor_lat(d, 1.4), 1.4), d, rtol=1e-12)
    assert np.all(g.depth_to_floor_lat(d, 1.4) < 0)


def test_boundary_at_or_above_horizon_is_infinite_not_nan():
    out = g.floor_lat_to_depth(np.array([0.0, 0.1, -1e-300, -0.0]), 1.5)
    assert np.isposinf(out[0]) and np.isposinf(out[1]) and np.isposinf(out[3])
    # just below the horizon: 1.5 / tan(1e-300) = 1.5e300 m, huge but finite
    assert out[2] == pytest.approx(1.5e300, rel=1e-12)
    assert not np.any(np.isnan(out))
    assert np.isinf(g.ceil_lat_to_depth(-0.1, 1.5, 2.8))


def test_ceiling_depth_round_trip():
    d = np.array([0.5, 2.0, 9.0])
    lat = g.depth_to_ceil_lat(d, 1.5, 2.9)
    assert np.all(lat > 0)
    np.testing.assert_allclose(np.tan(lat) * d, 1.4)
    np.testing.assert_allclose(g.ceil_lat_to_depth(lat, 1.5, 2.9), d)


# ---- polygons ------------------------------------------------------------------------
def test_ray_casting_square_by_hand():
    # along +y (lon 0) the wall y=4 is 4 m away; along -x (lon +90) x=-2 is 2 m; along +x 3 m; -y 1 m
    lons = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi - 1e-12])
    np.testing.assert_allclose(g.raycast_depth(SQUARE, lons), [4.0, 2.0, 3.0, 1.0], rtol=1e-9)
    # 45 deg towards (-x, +y): hits the x=-2 wall at (-2, 2)
    assert g.raycast_depth(SQUARE, np.array([np.pi / 4]))[0] == pytest.approx(2 * np.sqrt(2))


def test_ray_casting_occlusion_nearest_hit():
    # L-shaped room: from the origin, the far part behind the corner (1, 1) is hidden
    room = np.array([[-1, -1], [1, -1], [1, 1], [3, 1], [3, 3], [-1, 3]], float)
    lon = g.xy_to_lon(np.array([[3.0, 2.0]]))  # direction of a hidden wall point
    d = g.raycast_depth(room, lon)[0]
    # the ray hits the wall x = 1 first, at y = 2/3
    assert d == pytest.approx(np.hypot(1.0, 2.0 / 3.0))
    # an internal occluder closer than the wall blocks it
    occ = np.array([[-0.2, 1.5], [0.2, 1.5], [0.2, 1.7], [-0.2, 1.7]])
    assert g.raycast_depth(room, np.array([0.0]), [occ])[0] == pytest.approx(1.5)
    assert g.raycast_depth(room, np.array([0.0]))[0] == pytest.approx(3.0)


def test_polygon_columns_and_back():
    w = 1024
    floor, ceil, depth = g.polygon_columns(SQUARE, w, 1.5, 2.7)
    assert floor.shape == ceil.shape == depth.shape == (w,)
    assert np.all(floor < 0) and np.all(ceil > 0)
    poly = g.boundary_to_polygon(floor, 1.5)
    # every reconstructed point lies on the square's boundary
    x, y = poly[:, 0], poly[:, 1]
    on_edge = np.minimum.reduce([abs(x + 2), abs(x - 3), abs(y + 1), abs(y - 4)])
    assert on_edge.max() < 1e-9
    # per-column polygon misses only thin slivers at the four corners
    assert g.polygon_area(poly) == pytest.approx(25.0, rel=2e-3)
    assert g.polygon_area(poly) > 0  # counter-clockwise


def test_area_sign_and_l_room():
    l_room = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]], float)
    assert g.polygon_area(l_room) == pytest.approx(12.0)
    assert g.polygon_area(l_room[::-1]) == pytest.approx(-12.0)


def test_clean_polygon_drops_duplicates_and_collinear():
    p = np.array([[0, 0], [1, 0], [2, 0], [2, 0], [2, 2], [0, 2], [0, 0]], float)
    assert_same_cycle(g.clean_polygon(p), [[0, 0], [2, 0], [2, 2], [0, 2]])
    # clockwise input comes back counter-clockwise
    assert_same_cycle(g.clean_polygon(p[::-1]), [[0, 0], [2, 0], [2, 2], [0, 2]])


@pytest.mark.parametrize(
    "poly, message",
    [
        (np.array([[0, 0], [1, 0]], float), "at least 3"),
        (np.array([[0, 0], [1, 0], [2, 0]], float), "at least 3"),
        (np.array([[-1, -1], [2, 2], [2, -1], [-1, 1]], float), "intersects itself"),
        (np.array([[-1, -1], [1, -1], [1, 1], [0, -1.0], [-1, 1]], float), "intersects itself"),  # touching
        (np.array([[1, 1], [3, 1], [3, 3], [1, 3]], float), "not strictly inside"),
        (np.array([[0, -1], [2, -1], [2, 1], [0, 1]], float), "not strictly inside"),  # camera on an edge
        (np.array([[0, 0], [np.nan, 1], [1, 1]], float), "non-finite"),
    ],
)
def test_validate_polygon_rejects_degenerate(poly, message):
    with pytest.raises(ValueError, match=message):
        g.validate_polygon(poly, "room.json")
    with pytest.raises(ValueError, match="room.json"):
        g.validate_polygon(poly, "room.json")


def test_validate_polygon_orients_ccw():
    out = g.validate_polygon(SQUARE[::-1])
    assert g.polygon_area(out) == pytest.approx(25.0)


def test_visibility_polygon_steps_along_grazing_ray():
    room = np.array([[-1, -1], [1, -1], [1, 1], [3, 1], [3, 4], [-1, 4]], float)
    vis = g.visibility_polygon(room)
    # the grazing ray through (1, 1) continues to the far wall x = 3 at (3, 3)
    assert_same_cycle(vis, [[-1, 4], [-1, -1], [1, -1], [1, 1], [3, 3], [3, 4]])
    # a convex room is its own visibility polygon
    assert_same_cycle(g.visibility_polygon(SQUARE), SQUARE)
    # and the visible polygon casts exactly the same per-column depths as the room
    lons = g.column_lons(512)
    np.testing.assert_allclose(g.raycast_depth(vis, lons), g.raycast_depth(room, lons), rtol=1e-9)


def test_corners_and_corner_target():
    w = 64
    cols = g.visible_corner_columns(SQUARE, w)
    assert len(cols) == 4
    # corner (3, 4): lon = atan2(-3, 4)
    expect = g.lon_to_col(np.arctan2(-3.0, 4.0), w)
    assert np.min(np.abs(cols - expect)) < 1e-9
    t = g.corner_target(np.array([0.0, 10.0]), 16)
    assert t[0] == 1.0 and t[10] == 1.0
    assert t[15] == pytest.approx(0.96)  # wrap-around: one column from column 0
    assert t[5] == pytest.approx(0.96**5)
    hidden = np.array([[-1, -1], [1, -1], [1, 1], [3, 1], [3, 4], [-1, 4]], float)
    cols = g.visible_corner_columns(hidden, w)
    assert len(cols) == 5  # (3, 1) is behind the corner (1, 1)
    assert np.min(np.abs(cols - g.lon_to_col(np.arctan2(-3.0, 1.0), w))) > 1


def test_segment_columns_are_the_rays_through_a_wall_segment():
    # the wall ahead (y = 2, x from -2 to 2) spans longitudes -45..45 degrees: 16 of 64 columns
    front = g.segment_columns(np.array([-2.0, 2.0]), np.array([2.0, 2.0]), 64)
    assert front.sum() == 16 and front[24:40].all()
    # behind the camera the segment crosses the +-180 degree seam: the shorter arc, either order
    back = g.segment_columns(np.array([2.0, -2.0]), np.array([-2.0, -2.0]), 64)
    assert back.sum() == 16 and back[:8].all() and back[-8:].all()
    np.testing.assert_array_equal(back, g.segment_columns(np.array([-2.0, -2.0]), np.array([2.0, -2.0]), 64))
