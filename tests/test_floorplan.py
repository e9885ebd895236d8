"""Floor plans from per-column layouts: exact rooms, angled walls, occlusion, Manhattan snapping, ZInD."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from u2rle import geometry as g
from u2rle.floorplan import FloorPlanOptions, floor_plan, manhattan_axes
from u2rle.metrics import iou_2d

CAM_H = 1.5
CEIL_H = 2.7
# a pentagon with a 30-degree wall and no right angle at two of its corners (metres, CCW)
PENTAGON = np.array([[-2.0, -1.5], [2.5, -1.5], [2.5, 1.0], [0.5, 2.8], [-2.0, 2.0]])
# an L-shaped room; from the camera at the origin the inner corner (2, 1) hides part of the arm
# by hand: the 4.5 x 2.5 rectangle below y = 1, the triangle above its right part and the
# trapezoid above its left part
PENTAGON_AREA = 4.5 * 2.5 + 0.5 * 2.0 * 1.8 + 0.5 * (1.0 + 1.8) * 2.5  # 16.55 m^2
L_ROOM = np.array([[-1.0, -1.0], [3.0, -1.0], [3.0, 4.0], [2.0, 4.0], [2.0, 1.0], [-1.0, 1.0]])


def _columns(poly: np.ndarray, width: int, occluders=()):
    floor, ceil, _ = g.polygon_columns(poly, width, CAM_H, CEIL_H, occluders)
    corner = g.corner_target(g.visible_corner_columns(poly, width, occluders), width)
    return floor, ceil, corner


def _match(plan_v: np.ndarray, true_v: np.ndarray) -> np.ndarray:
    """Distance from each true vertex to the nearest plan vertex."""
    return np.linalg.norm(true_v[:, None] - plan_v[None], axis=2).min(1)


@pytest.mark.parametrize("width", [256, 1024])
@pytest.mark.parametrize("with_corners", [True, False])
def test_pentagon_is_recovered_exactly(width, with_corners):
    floor, ceil, corner = _columns(PENTAGON, width)
    plan = floor_plan(floor, CAM_H, corner=corner if with_corners else None, ceil_lat=ceil)
    assert plan.method == "corners+lines"
    assert plan.n_corners == 5
    # line intersections put the corners where they are, not at the nearest column
    assert _match(plan.vertices_m, PENTAGON).max() < 0.01
    area = PENTAGON_AREA
    assert plan.area_m2 == pytest.approx(area, rel=2e-3)
    perimeter = float(np.linalg.norm(np.roll(PENTAGON, -1, 0) - PENTAGON, axis=1).sum())
    assert plan.perimeter_m == pytest.approx(perimeter, rel=2e-3)
    # the 2.0 m x 1.8 m sloping wall keeps its angle (atan2(1.8, -2.0) = 138.0 degrees)
    data = plan.to_json()
    dirs = [w["direction_deg"] for w in data["walls"]]
    assert min(abs(d - math.degrees(math.atan2(1.8, -2.0))) for d in dirs) < 0.5
    assert plan.ceiling_height_m == pytest.approx(CEIL_H, abs=1e-6)
    assert plan.iou_to_columns > 0.99
    assert iou_2d(plan.vertices_m, PENTAGON) > 0.995


def test_pentagon_area_by_hand():
    assert abs(g.polygon_area(PENTAGON)) == pytest.approx(PENTAGON_AREA)


def test_occlusion_edge_is_radial_and_marked():
    floor, _, corner = _columns(L_ROOM, 1024)
    plan = floor_plan(floor, CAM_H, corner=corner)
    visible = g.visibility_polygon(L_ROOM)
    assert "occlusion" in plan.edge_kinds
    i = plan.edge_kinds.index("occlusion")
    a, b = plan.vertices_m[i], plan.vertices_m[(i + 1) % plan.n_corners]
    # an occlusion edge lies on a ray from the camera
    assert abs(a[0] * b[1] - a[1] * b[0]) / (np.linalg.norm(a) * np.linalg.norm(b)) < 0.01
    assert plan.n_corners == len(visible)
    assert _match(plan.vertices_m, visible).max() < 0.03
    assert iou_2d(plan.vertices_m, visible) > 0.99


def test_spurious_corner_peaks_are_merged_and_noise_tolerated():
    width = 512
    room = np.array([[-2.0, -1.0], [3.0, -1.0], [3.0, 2.5], [-2.0, 2.5]])
    floor, ceil, corner = _columns(room, width)
    rng = np.random.default_rng(0)
    corner = corner.copy()
    corner[[40, 200, 333]] = 0.9  # peaks in the middle of walls
    px = np.pi / (width / 2)
    noisy = floor + 0.3 * px * np.convolve(np.pad(rng.normal(size=width), 3, mode="wrap"), np.ones(7) / 7, "valid")
    plan = floor_plan(noisy, CAM_H, corner=corner, ceil_lat=ceil)
    assert plan.n_corners == 4
    assert _match(plan.vertices_m, room).max() < 0.1
    assert plan.area_m2 == pytest.approx(17.5, rel=0.02)


def test_manhattan_snaps_only_walls_near_right_angles():
    # a rectangle whose right wall leans by 2 degrees, plus a 30-degree corner cut
    lean = math.tan(math.radians(2.0)) * 3.0
    room = np.array([[-2.0, -1.0], [3.0, -1.0], [3.0 + lean, 2.0], [1.5, 2.9], [-2.0, 2.9]])
    floor, _, corner = _columns(room, 1024)
    free = floor_plan(floor, CAM_H, corner=corner)
    snapped = floor_plan(floor, CAM_H, corner=corner, manhattan=True)
    assert free.n_corners == snapped.n_corners == 5
    angles = {w["start"]: w["direction_deg"] for w in snapped.to_json()["walls"]}
    flags = snapped.edge_manhattan
    assert sum(flags) == 4 and not all(flags)
    offs = {i: (a + 45.0) % 90.0 - 45.0 for i, a in angles.items()}  # signed, modulo 90 degrees
    on_axes = [offs[i] for i in offs if flags[i]]
    assert max(on_axes) - min(on_axes) < 2e-3  # exactly perpendicular / parallel to each other
    assert abs(on_axes[0]) < 1.0  # the axes follow the long straight walls (the lean moves them ~0.4 deg)
    cut = [abs(offs[i]) for i in offs if not flags[i]]
    assert cut and min(cut) > 20  # the corner cut keeps its ~30 degrees
    free_dirs = [w["direction_deg"] for w in free.to_json()["walls"]]
    assert any(abs((a + 45.0) % 90.0 - 45.0 - 2.0) < 0.2 or abs((a + 45.0) % 90.0 - 45.0 + 2.0) < 0.2
               for a in free_dirs)  # without --manhattan the lean is kept
    assert snapped.manhattan and not free.manhattan


def test_manhattan_axes_by_hand():
    dirs = np.array([[1.0, 0.02], [0.0, 1.0], [-1.0, -0.01], [1.0, 1.0]])  # the last is 45 degrees off
    axis, agree = manhattan_axes(dirs, np.array([4.0, 3.0, 4.0, 1.0]), 5.0)
    assert agree.tolist() == [True, True, True, False]
    # 4 x angle: 4 atan(0.02) ~ 0.08, 4 (pi/2) = 0 and 4 (atan2(-0.01, -1)) ~ 0.04 (mod 2 pi)
    a1, a3 = 4 * math.atan(0.02), 4 * math.atan(0.01)
    expected = math.atan2(4 * math.sin(a1) + 4 * math.sin(a3), 4 * math.cos(a1) + 3 + 4 * math.cos(a3)) / 4
    assert axis == pytest.approx(expected, abs=1e-9)


def test_json_schema_and_errors():
    floor, ceil, corner = _columns(PENTAGON, 256)
    data = floor_plan(floor, CAM_H, corner=corner, ceil_lat=ceil).to_json()
    json.dumps(data)
    assert set(data) == {"vertices_m", "vertex_columns", "n_corners", "area_m2", "perimeter_m", "walls",
                         "ceiling_height_m", "camera_height_m", "method", "manhattan", "iou_to_columns", "frame",
                         "area_sigma_m2", "area_interval_m2", "area_interval_95_m2", "uncertainty"}
    # without a sigma there is no ±: the keys are there, empty
    assert data["area_interval_m2"] is None and data["uncertainty"] is None
    assert all(w["distance_sigma_m"] is None and w["length_sigma_m"] is None for w in data["walls"])
    assert all(w["distance_m"] is not None for w in data["walls"])
    assert len(data["vertices_m"]) == data["n_corners"] == len(data["walls"]) == len(data["vertex_columns"])
    ring = np.array(data["vertices_m"])
    assert shapely.Polygon(ring).area == pytest.approx(data["area_m2"], rel=1e-3)
    assert g.polygon_area(ring) > 0  # counter-clockwise
    assert sum(w["length_m"] for w in data["walls"]) == pytest.approx(data["perimeter_m"], abs=1e-3)
    assert data["camera_height_m"] == CAM_H
    with pytest.raises(ValueError, match="corner has 10 columns"):
        floor_plan(floor, CAM_H, corner=np.zeros(10))
    with pytest.raises(ValueError, match="camera height"):
        floor_plan(floor, 0.0)
    with pytest.raises(ValueError, match="tolerance"):
        FloorPlanOptions(tolerance_px=0)


def test_zind_visible_layouts(zind_root):
    """On every usable ZInD sample pano, the plan keeps the per-column polygon's IoU."""
    from u2rle.data.zind import open_zind

    samples = open_zind(zind_root, selection="all", require_flat_ceiling=False)
    assert len(samples) >= 10
    width = 1024
    diffs, counts = [], []
    for s in samples:
        floor, ceil, _ = s.columns(width)
        corner = g.corner_target(s.corner_columns(width), width)
        gt = g.visibility_polygon(s.polygon_m, s.occluders_m)
        raw = g.boundary_to_polygon(floor, s.camera_height_m)
        plan = floor_plan(floor, s.camera_height_m, corner=corner, ceil_lat=ceil)
        diffs.append(100 * (iou_2d(plan.vertices_m, gt) - iou_2d(raw, gt)))
        annotated = len(np.asarray(shapely.Polygon(gt).simplify(0.05).exterior.coords)) - 1
        counts.append(plan.n_corners - annotated)
        assert plan.ceiling_height_m == pytest.approx(s.ceiling_height_m, rel=1e-6)
    assert abs(np.mean(diffs)) < 0.5 and min(diffs) > -2.0
    assert np.mean(np.abs(counts) <= 1) >= 0.8


def test_sigma_widens_the_tolerance_for_uncertain_boundaries():
    width = 512
    room = np.array([[-2.0, -1.0], [3.0, -1.0], [3.0, 2.5], [-2.0, 2.5]])
    floor, _, corner = _columns(room, width)
    rng = np.random.default_rng(1)
    px = np.pi / (width / 2)
    wiggle = np.convolve(np.pad(rng.normal(size=width), 8, mode="wrap"), np.ones(17) / 17, "valid")
    noisy = floor + 1.5 * px * wiggle / wiggle.std()  # a boundary off by 1.5 px (std), smoothly
    blind = floor_plan(noisy, CAM_H, corner=corner)
    aware = floor_plan(noisy, CAM_H, corner=corner, sigma=np.full(width, 1.5 * px))
    assert blind.n_corners > 6  # 1 px of tolerance follows the wiggles
    assert aware.n_corners == 4  # 2.5 sigma of tolerance does not
    assert _match(aware.vertices_m, room).max() < 0.25  # 1.5 px is 0.19 m at the far corners (3.9 m away)
    raw_area = abs(g.polygon_area(g.boundary_to_polygon(noisy, CAM_H)))
    assert aware.area_m2 == pytest.approx(raw_area, rel=0.03)  # the plan keeps the boundary's area
    assert aware.area_m2 == pytest.approx(17.5, rel=0.06)  # which the noise has moved a little
    # an absurd sigma widens the tolerance no further than 4 px (the default cap), i.e. as 1.6 px would
    capped = floor_plan(noisy, CAM_H, corner=corner, sigma=np.full(width, 1.0))
    at_cap = floor_plan(noisy, CAM_H, corner=corner, sigma=np.full(width, 4.0 / 2.5 * px))
    np.testing.assert_allclose(capped.vertices_m, at_cap.vertices_m)
