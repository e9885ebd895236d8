"""The synthetic dataset: determinism, exact ground truth in the pixels, room statistics, cache, export.

Small widths (256 / 512) and a few hundred geometry-only rooms keep this file fast.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import pickle
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from u2rle import geometry
from u2rle.data import SampleList, open_dataset, parse_data_spec
from u2rle.data.augment import pano_stretch
from u2rle.data.render import (
    LABEL_CEILING,
    LABEL_FLOOR,
    LABEL_FURNITURE,
    LABEL_WALL,
    render_room,
    wall_hits,
)
from u2rle.data.synthetic import (
    PROFILES,
    ROOM_TYPES,
    SyntheticRender,
    export,
    is_manhattan,
    open_synthetic,
)

W = 256
N_STATS = 400  # rooms per profile for the distribution tests (geometry only)


@pytest.fixture(scope="module")
def stats_rooms() -> dict[str, list]:
    """Rooms and metadata of the first N_STATS training rooms of each profile."""
    out = {}
    for prof in PROFILES:
        ds = open_synthetic(n=N_STATS, seed=0, profile=prof)
        out[prof] = [ds.room(i) for i in range(N_STATS)]
    return out


def _digest(img: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()


def _labels_by_shapely(room, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Layout labels computed without u2rle's ray casting: ``(labels (H, W), margin (H, W))``.

    Each column's horizontal ray (longitude ``((c + 0.5) / W - 0.5) 2 pi``, direction
    ``(-sin, cos)``) is intersected with the room outline by shapely; the nearest hit is
    the wall distance ``d``. A pixel (latitude ``(0.5 - (r + 0.5) / H) pi``) is floor when
    its floor point lies nearer than the wall (``h_cam / tan(-lat) < d``), ceiling when
    its ceiling point does (``(h_ceil - h_cam) / tan(lat) < d``), wall otherwise.
    ``margin`` is ``|point distance / d - 1|`` (how near the pixel is to a boundary).
    """
    h = width // 2
    lon = ((np.arange(width) + 0.5) / width - 0.5) * 2 * np.pi
    far = 1e3
    rays = shapely.linestrings(np.stack([np.zeros((width, 2)), far * np.stack([-np.sin(lon), np.cos(lon)], 1)], 1))
    hits = shapely.intersection(rays, shapely.Polygon(room.polygon).exterior)
    xy, col = shapely.get_coordinates(hits, return_index=True)
    wall = np.full(width, np.inf)
    np.minimum.at(wall, col, np.hypot(xy[:, 0], xy[:, 1]))
    assert np.all(np.isfinite(wall))
    lat = ((0.5 - (np.arange(h) + 0.5) / h) * np.pi)[:, None]  # (H, 1)
    with np.errstate(divide="ignore"):
        floor_d = np.where(lat < 0, room.camera_height / np.tan(-lat), np.inf)  # (H, 1)
        ceil_d = np.where(lat > 0, (room.ceiling_height - room.camera_height) / np.tan(lat), np.inf)
    point_d = np.minimum(floor_d, ceil_d)  # (H, 1): where the pixel's ray meets floor or ceiling
    labels = np.where(floor_d < wall[None], LABEL_FLOOR, np.where(ceil_d < wall[None], LABEL_CEILING, LABEL_WALL))
    return labels, np.abs(point_d / wall[None] - 1.0)


# --------------------------------------------------------------------------------------
# Contract
# --------------------------------------------------------------------------------------
def test_open_dataset_contract():
    ds = open_dataset("synthetic", n=20, seed=1)
    assert isinstance(ds, SampleList) and len(ds) == 20
    s = ds[3]
    assert s.image_path is None and s.occluders_m == ()
    assert s.name == "synthetic-s1-train-000003"
    assert s.meta["room_type"] in ROOM_TYPES and s.meta["profile"] == "default"
    assert s.meta["n_corners"] == len(s.polygon_m)
    assert isinstance(s.render, SyntheticRender)
    img = s.load_image(W)
    assert img.shape == (W // 2, W, 3) and img.dtype == np.uint8
    assert img.std() > 10  # a picture, not a flat fill
    assert ds[-1].name == ds[19].name
    assert [x.name for x in ds[2:4]] == [ds[2].name, ds[3].name]
    with pytest.raises(IndexError):
        ds[20]


def test_options_are_checked():
    with pytest.raises(TypeError):
        open_dataset("synthetic", n=4, colour="red")
    with pytest.raises(ValueError):
        open_synthetic(n=4, profile="huge")
    with pytest.raises(ValueError):
        open_synthetic(n=4, split="holdout")
    with pytest.raises(ValueError):
        open_synthetic(n=4, room_types=["castle"])
    only = open_synthetic(n=6, room_types="open_space")
    assert {only.room(i)[1]["room_type"] for i in range(6)} == {"open_space"}


def test_splits_are_separate_streams():
    train = open_synthetic(n=40, seed=0)
    val = open_synthetic(n=40, seed=0, split="val")
    test = open_synthetic(n=40, seed=0, split="test", test_size=7)
    assert len(train) == 40 and len(val) == 5 and len(test) == 7
    assert len(open_synthetic(n=8, split="val")) == 4  # max(4, n // 8)
    assert val[0].name == "synthetic-s0-val-000000" and test[0].name == "synthetic-s0-test-000000"
    assert open_synthetic(n=3, split="train")[1].name == open_synthetic(n=3)[1].name
    polys = [d[0].polygon_m for d in (train, val, test)]
    assert not np.array_equal(polys[0], polys[1]) and not np.array_equal(polys[1], polys[2])
    assert open_synthetic(n=2, profile="far")[0].name == "synthetic-far-s0-train-000000"


# --------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------
def test_access_order_does_not_matter():
    a = open_synthetic(n=12, seed=4)
    b = open_synthetic(n=12, seed=4)
    forward = [a[i] for i in range(12)]
    backward = [b[i] for i in reversed(range(12))][::-1]
    for x, y in zip(forward, backward, strict=True):
        assert x.name == y.name
        np.testing.assert_array_equal(x.polygon_m, y.polygon_m)
        assert x.camera_height_m == y.camera_height_m and x.meta == y.meta
    assert _digest(forward[7].load_image(W)) == _digest(open_synthetic(n=12, seed=4)[7].load_image(W))
    assert not np.array_equal(forward[0].polygon_m, open_synthetic(n=12, seed=5)[0].polygon_m)


def test_same_scene_at_every_width():
    """A sample rendered at 256 px looks like its 1024 px render scaled down (textures included)."""
    ds = open_synthetic(n=4, seed=8)
    for i in range(4):
        room = ds[i].render.room
        small = render_room(room, 256, degrade=False).astype(np.float32)
        down = cv2.resize(render_room(room, 1024, degrade=False), (256, 128), interpolation=cv2.INTER_AREA)
        other = render_room(ds[(i + 1) % 4].render.room, 256, degrade=False).astype(np.float32)
        assert np.abs(down - small).mean() < 10.0 < np.abs(other - small).mean()


def test_furniture_keeps_room_and_ground_truth():
    with_f = open_synthetic(n=10, seed=2)
    without = open_synthetic(n=10, seed=2, furniture=False)
    n_boxes = 0
    for i in range(10):
        a, b = with_f[i], without[i]
        np.testing.assert_array_equal(a.polygon_m, b.polygon_m)
        assert b.meta["furniture"] == []
        room = a.render.room
        lab = render_room(room, W, layers="labels")
        np.testing.assert_array_equal(lab, render_room(b.render.room, W, layers="labels"))
        if room.boxes:
            n_boxes += 1
            lab_f = render_room(room, W, layers="labels_furniture")
            assert (lab_f == LABEL_FURNITURE).any()
            np.testing.assert_array_equal(lab_f[lab_f != LABEL_FURNITURE], lab[lab_f != LABEL_FURNITURE])
    assert n_boxes >= 5


def test_same_image_in_a_child_process_and_from_a_pickle(tmp_path: Path):
    """A fresh process regenerates the sample identically; an unpickled sample renders identically."""
    ds = open_synthetic(n=30, seed=9, split="val", val_size=30)
    sample = ds[17]
    pickle_path = tmp_path / "sample.pkl"
    pickle_path.write_bytes(pickle.dumps(sample))
    code = (
        "import hashlib, pickle, sys, numpy as np\n"
        "from u2rle.data.synthetic import open_synthetic\n"
        "d = lambda im: hashlib.sha256(np.ascontiguousarray(im).tobytes()).hexdigest()\n"
        f"fresh = open_synthetic(n=30, seed=9, split='val', val_size=30)[17].load_image({W})\n"
        f"loaded = pickle.load(open(sys.argv[1], 'rb')).load_image({W})\n"
        "print(d(fresh), d(loaded))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(pickle_path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    fresh, loaded = out.stdout.split()
    here = _digest(sample.load_image(W))
    assert fresh == here and loaded == here


# --------------------------------------------------------------------------------------
# Exactness: the ground truth is in the pixels
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("width", [256, 512])
def test_label_map_is_the_ground_truth(width: int):
    # The rendered label map against labels from shapely ray-outline intersections (no
    # u2rle geometry): equal at every pixel except, at most, within 1e-9 of a boundary.
    ds = open_synthetic(n=16, seed=3)
    for i in range(16):
        room = ds[i].render.room
        got = render_room(room, width, layers="labels")
        want, margin = _labels_by_shapely(room, width)
        assert got.shape == want.shape == (width // 2, width)
        assert np.all((got == want) | (margin < 1e-9)), i
        assert len(np.unique(got)) == 3


def test_wall_hits_agree_with_geometry():
    ds = open_synthetic(n=20, seed=6)
    dirs = geometry.lon_to_dir(geometry.column_lons(512))
    for i in range(20):
        poly = ds[i].polygon_m
        t, edge, u = wall_hits(poly, dirs)
        np.testing.assert_allclose(t, geometry.raycast_depth(poly, geometry.column_lons(512)), rtol=1e-12)
        a, b = poly[edge], np.roll(poly, -1, axis=0)[edge]
        np.testing.assert_allclose(a + u[:, None] * (b - a), t[:, None] * dirs, atol=1e-9)


def _boundary_steps(sample, width: int, degrade: bool) -> tuple[np.ndarray, np.ndarray]:
    """Vertical grey steps around the GT rows: ``(9, W)`` for the floor and the ceiling line.

    Row ``k`` holds the step between image rows ``g + k - 4`` and ``g + k - 3``, ``g`` the
    last wall row (floor line) or the last ceiling row (ceiling line): row 4 is the GT step.
    """
    h = width // 2
    lat = geometry.row_to_lat(np.arange(h), h)
    img = sample.load_image(width) if degrade else render_room(sample.render.room, width, degrade=False)
    step = np.abs(np.diff(img.astype(np.float32).mean(axis=2), axis=0))  # (H - 1, W)
    floor_lat, ceil_lat, _ = sample.columns(width)
    last_wall = (lat[:, None] >= floor_lat[None]).sum(axis=0) - 1
    last_ceil = (lat[:, None] > ceil_lat[None]).sum(axis=0) - 1
    cols = np.arange(width)
    return tuple(
        np.stack([step[np.clip(g + k, 0, h - 2), cols] for k in range(-4, 5)]) for g in (last_wall, last_ceil)
    )


def test_rgb_edges_sit_on_the_ground_truth():
    """Without furniture, the picture steps at the GT floor and ceiling rows, not a pixel off.

    Clean render: the GT step is at least twice the steps 1-2 px further into the floor
    (resp. the ceiling), where no structural edge lies (baseboards and crown mouldings sit
    on the wall side). Full camera model (blur, noise, JPEG): a step of more than 8 grey
    levels within 1 px of the GT row.
    """
    width = 512
    ds = open_synthetic(n=16, seed=11, furniture=False)
    exact, strong = {"floor": [], "ceiling": []}, {"floor": [], "ceiling": []}
    for i in range(16):
        floor, ceil = _boundary_steps(ds[i], width, degrade=False)
        exact["floor"].append(np.mean(floor[4] > 2.0 * floor[5:7].max(axis=0)))
        exact["ceiling"].append(np.mean(ceil[4] > 2.0 * ceil[2:4].max(axis=0)))
        floor, ceil = _boundary_steps(ds[i], width, degrade=True)
        strong["floor"].append(np.mean(floor[3:6].max(axis=0) > 8.0))
        strong["ceiling"].append(np.mean(ceil[3:6].max(axis=0) > 8.0))
    assert np.mean(exact["floor"]) > 0.9 and np.mean(exact["ceiling"]) > 0.9, exact
    assert np.mean(strong["floor"]) > 0.9 and np.mean(strong["ceiling"]) > 0.85, strong


def test_stretched_labels_match_the_stretched_room():
    stretch = pano_stretch
    kwargs = (
        {"interpolation": cv2.INTER_NEAREST}
        if "interpolation" in inspect.signature(stretch).parameters
        else {}
    )
    ds = open_synthetic(n=6, seed=12)
    for i in range(6):
        room = ds[i].render.room
        for kx, kz in ((1.6, 1.0), (0.7, 1.3), (2.0, 0.5)):
            lab = render_room(room, W, layers="labels")
            got = np.asarray(stretch(lab, kx, kz, **kwargs))
            want = render_room(room.scaled(kx, kz), W, layers="labels")
            # compare away from class boundaries (+-1 px)
            edge = np.zeros(want.shape, bool)
            edge[1:] |= want[1:] != want[:-1]
            edge[:-1] |= want[1:] != want[:-1]
            edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert (got == want)[~edge].mean() >= 0.98, (i, kx, kz)


# --------------------------------------------------------------------------------------
# Room statistics (geometry only)
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", list(PROFILES))
def test_room_type_mix(stats_rooms, profile: str):
    rooms = stats_rooms[profile]
    counts = Counter(meta["room_type"] for _, meta in rooms)
    assert set(counts) == set(ROOM_TYPES)
    for t, p in PROFILES[profile].mix.items():
        tol = 4.0 * np.sqrt(p * (1 - p) / N_STATS) + 0.01
        assert abs(counts[t] / N_STATS - p) <= tol, (t, counts[t] / N_STATS, p)
    assert all(meta["profile"] == profile for _, meta in rooms)


def test_rooms_are_valid_and_camera_inside(stats_rooms):
    corners = Counter()
    for rooms in stats_rooms.values():
        for room, meta in rooms:
            poly = geometry.validate_polygon(room.polygon)
            assert len(poly) == len(room.polygon) == meta["n_corners"]
            corners[len(poly)] += 1
            shape = Polygon(poly)
            assert shape.exterior.distance(Point(0.0, 0.0)) >= 0.3 - 1e-9
            diameter = np.linalg.norm(poly[:, None] - poly[None], axis=2).max()
            assert diameter <= 15.0 * np.sqrt(2) + 1e-6  # no side over 15 m
            assert 1.2 <= room.camera_height <= 1.7 and 2.3 <= room.ceiling_height <= 3.5
            for b in room.boxes:
                assert shape.contains(Polygon(b.footprint)) and b.height < room.ceiling_height
            if meta["room_type"] == "non_manhattan":
                assert not is_manhattan(poly, tol_deg=8.0)  # some wall well off the others' axes
            else:
                assert is_manhattan(poly)
            if meta["room_type"] == "rectangle":
                assert len(poly) == 4
    assert min(corners) == 4 and max(corners) >= 12


def test_rooms_are_randomly_rotated(stats_rooms):
    angles = []
    for room, meta in stats_rooms["default"]:
        if meta["room_type"] == "rectangle":
            e = room.polygon[1] - room.polygon[0]
            angles.append(np.mod(np.arctan2(e[1], e[0]), np.pi / 2))
    hist = np.histogram(angles, bins=4, range=(0, np.pi / 2))[0]
    assert hist.min() > 0.1 * len(angles)


def test_depth_profiles(stats_rooms):
    frac = {}
    lons = geometry.column_lons(128)
    for profile, rooms in stats_rooms.items():
        d = np.concatenate([geometry.raycast_depth(room.polygon, lons) for room, _ in rooms])
        frac[profile] = (np.mean(d <= 4.0), np.mean(d > 7.0), d.max())
    within, beyond7, dmax = frac["default"]
    assert 0.85 <= within <= 0.95 and dmax > 10.0  # ZInD-like: most walls near, a tail past 10 m
    within, beyond7, _ = frac["far"]
    assert within < 0.45 and beyond7 > 0.2  # distant walls dominate


# --------------------------------------------------------------------------------------
# Cache and export
# --------------------------------------------------------------------------------------
def test_cache_hit_returns_identical_bytes(tmp_path: Path):
    ds = open_synthetic(n=3, seed=1, cache_dir=tmp_path)
    s = ds[1]
    first = s.load_image(W)
    path = s.render.cache_path(W)
    assert path is not None and path.is_file() and path.parent == tmp_path
    stamp = path.stat().st_mtime_ns
    again = open_synthetic(n=3, seed=1, cache_dir=tmp_path)[1].load_image(W)
    assert _digest(again) == _digest(first) and path.stat().st_mtime_ns == stamp
    assert _digest(first) == _digest(open_synthetic(n=3, seed=1)[1].load_image(W))  # same as uncached
    assert s.render.cache_path(2 * W) != path
    assert open_synthetic(n=3, seed=1, cache_dir=tmp_path, furniture=False)[1].render.cache_path(W) != path


def test_export_u2rle_round_trip(tmp_path: Path):
    count = export(tmp_path, n=3, seed=2, width=W)
    assert count == 3
    ds = open_synthetic(n=3, seed=2)
    for s in ds:
        label = json.loads((tmp_path / "label" / f"{s.name}.json").read_text())
        np.testing.assert_allclose(np.array(label["polygon_m"]), s.polygon_m)
        assert (
            label["camera_height_m"] == s.camera_height_m and label["ceiling_height_m"] == s.ceiling_height_m
        )
        assert label["meta"]["room_type"] == s.meta["room_type"] and label["width"] == W
        img = cv2.cvtColor(cv2.imread(str(tmp_path / "img" / f"{s.name}.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(img, s.load_image(W))


def test_export_horizonnet(tmp_path: Path):
    assert export(tmp_path, n=2, seed=0, width=W, fmt="horizonnet") == 2
    assert len(list((tmp_path / "img").iterdir())) == 2 and len(list((tmp_path / "label_cor").iterdir())) == 2
    with pytest.raises(ValueError):
        export(tmp_path, n=1, width=W, fmt="coco")


def _doorway_columns(room, feature, width: int) -> np.ndarray:
    """The columns (boolean, ``(width,)``) whose rays pass through a wall feature."""
    p = room.polygon
    a, b = p[feature.edge], p[(feature.edge + 1) % len(p)]
    return geometry.segment_columns(a + feature.f0 * (b - a), a + feature.f1 * (b - a), width)


def test_open_doors_open_only_the_doors_and_never_move_the_ground_truth():
    shut = open_synthetic(n=16, seed=5, clutter="home", degrade=False)
    none = open_synthetic(n=16, seed=5, clutter="home", degrade=False, open_doors=0.0)
    ajar = open_synthetic(n=16, seed=5, clutter="home", degrade=False, open_doors=1.0)
    opened = 0
    for i in range(16):
        (r0, m0), (rn, _), (r1, m1) = shut.room(i), none.room(i), ajar.room(i)
        assert rn.features == r0.features  # open_doors=0 is the default room, draw for draw
        assert none[i].render.key == shut[i].render.key and ajar[i].render.key != shut[i].render.key
        assert np.array_equal(r1.polygon, r0.polygon) and r1.camera_height == r0.camera_height
        assert np.array_equal(ajar[i].columns(128)[2], shut[i].columns(128)[2])
        assert [b.kind for b in r1.boxes] == [b.kind for b in r0.boxes]
        assert m1["n_doors"] == sum(f.kind == "glass_door" for f in r0.features)
        assert m1["n_openings"] == m0["n_openings"] + sum(f.kind == "door" for f in r0.features)
        doors = [(f0, f1) for f0, f1 in zip(r0.features, r1.features, strict=True) if f0.kind == "door"]
        assert all(f1.kind == "opening" and f1.variant == 1 and (f1.f0, f1.f1, f1.z1) == (f0.f0, f0.f1, f0.z1)
                   for f0, f1 in doors)
        if not doors:
            continue
        # the pixels change inside the doorways only (the light comes from windows and lamps)
        w = 256
        diff = np.abs(ajar[i].load_image(w).astype(int) - shut[i].load_image(w).astype(int)).max(axis=(0, 2))
        inside = np.zeros(w, bool)
        for _, f1 in doors:
            inside |= _doorway_columns(r1, f1, w)
        grown = inside.copy()  # two columns of resampling either side of a doorway (and faint blur beyond)
        for k in (-2, -1, 1, 2):
            grown |= np.roll(inside, k)
        assert diff[inside].max() > 40 and diff[~grown].max() <= 3  # a doorway shows another room
        opened += 1
    assert opened >= 8
    with pytest.raises(ValueError, match="open_doors"):
        open_synthetic(n=4, open_doors=1.5)


def test_ceiling_range_moves_only_the_ceiling():
    base = open_synthetic(n=24, seed=7, degrade=False)
    low = open_synthetic(**parse_data_spec("synthetic:n=24,seed=7,degrade=false,ceiling=2.2:2.5")[2])
    assert low.ceiling == (2.2, 2.5) and "ceiling=2.2:2.5" in low.description
    heights = []
    for i in range(24):
        (r0, _), (r1, _) = base.room(i), low.room(i)
        assert np.array_equal(r1.polygon, r0.polygon) and r1.camera_height == r0.camera_height
        assert 2.2 <= r1.ceiling_height <= 2.5 and low[i].render.key != base[i].render.key
        fl0, cl0, d0 = base[i].columns(64)
        fl1, cl1, d1 = low[i].columns(64)
        assert np.array_equal(d1, d0) and np.array_equal(fl1, fl0)  # the floor boundary is the same room's
        # a lower ceiling: the ceiling line comes down, exactly as the geometry says
        np.testing.assert_allclose(np.tan(cl1) * d1, r1.ceiling_height - r1.camera_height, rtol=1e-9)
        heights.append(r1.ceiling_height)
    assert np.std(heights) > 0.05  # drawn, not pinned
    assert open_synthetic(n=24, seed=7, degrade=False, ceiling=[2.2, 2.5]).room(3)[0].ceiling_height == heights[3]
    for bad in ("2.5", "1.5:2.4", "2.6:2.4", "a:b"):
        with pytest.raises(ValueError, match="ceiling"):
            open_synthetic(n=4, ceiling=bad)
