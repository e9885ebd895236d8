"""The ZInD loader on the real sample tour (``U2RLE_ZIND_SAMPLE`` or the default path, see conftest)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from u2rle import geometry as g
from u2rle.data import open_dataset

W = 1024


def test_counts_and_skip_reasons(zind_root):
    ds = open_dataset("zind", zind_root)
    # 23 panos: 4 taken outside their room, 10 secondary, 1 non-flat ceiling -> 8 usable
    assert len(ds) == 8
    assert ds.skipped == {"outside the room": 4, "not primary": 10, "ceiling not flat": 1}
    every = open_dataset("zind", zind_root, selection="all", require_flat_ceiling=False)
    assert len(every) == 19 and every.skipped == {"outside the room": 4}
    secondary = open_dataset("zind", zind_root, selection="secondary", require_flat_ceiling=False)
    assert len(secondary) == 19 - 9  # 9 primaries among the inside panos


def test_splits_are_disjoint_by_room_and_cover_everything(zind_root):
    kw = dict(selection="all", require_flat_ceiling=False)
    parts = {s: open_dataset("zind", zind_root, split=s, **kw) for s in ("train", "val", "test")}
    names = {s: {x.name for x in d} for s, d in parts.items()}
    assert all(names.values())
    assert not (names["train"] & names["val"]) and not (names["train"] & names["test"])
    assert not (names["val"] & names["test"])
    assert set().union(*names.values()) == {x.name for x in open_dataset("zind", zind_root, **kw)}
    rooms = {s: {x.name.split("_partial")[0] for x in d} for s, d in parts.items()}
    assert not (rooms["train"] & rooms["val"]) and not (rooms["train"] & rooms["test"])
    # deterministic
    again = open_dataset("zind", zind_root, split="val", **kw)
    assert [x.name for x in again] == [x.name for x in parts["val"]]


def test_rooms_and_exclude_rooms_pick_complete_rooms(zind_root):
    from u2rle.data import open_spec
    from u2rle.data.appearance import rooms_of

    kw = dict(selection="all", require_flat_ceiling=False)
    every = open_dataset("zind", zind_root, **kw)
    by_room: dict[str, list[str]] = {}
    for x in every:
        by_room.setdefault(next(iter(rooms_of([x]))), []).append(x.name)
    assert len(by_room) >= 3
    first, second = sorted(by_room)[:2]
    # a tail of the key, the whole key, a "+"-joined string and a sequence name the same rooms
    tail = first.split("/")[-1]
    one = open_dataset("zind", zind_root, rooms=tail, **kw)
    assert sorted(x.name for x in one) == sorted(by_room[first])
    assert [x.name for x in open_dataset("zind", zind_root, rooms=first, **kw)] == [x.name for x in one]
    two = open_spec(f"zind:{zind_root},selection=all,require_flat_ceiling=false,rooms={tail}+{second}")
    assert sorted(x.name for x in two) == sorted(by_room[first] + by_room[second])
    rest = open_dataset("zind", zind_root, exclude_rooms=[first, second], **kw)
    assert sorted(x.name for x in rest) == sorted(n for r, ns in by_room.items() if r not in (first, second)
                                                  for n in ns)
    # applied after the split: the rooms of a split, less one, are the split less its panoramas
    train = open_dataset("zind", zind_root, split="train", **kw)
    held = next(iter(rooms_of([train[0]])))
    fold = open_dataset("zind", zind_root, split="train", exclude_rooms=held, **kw)
    assert sorted(x.name for x in fold) == sorted(x.name for x in train if x.name not in by_room[held])
    with pytest.raises(ValueError, match="complete_room_99"):
        open_dataset("zind", zind_root, rooms="complete_room_99", **kw)
    with pytest.raises(ValueError, match="no complete room named 'room_0'"):
        open_dataset("zind", zind_root, exclude_rooms="room_0", **kw)  # a tail at "/" only, not a prefix


def test_metric_scale_and_heights(zind_root):
    ds = open_dataset("zind", zind_root)
    data = json.loads((zind_root / "000" / "zind_data.json").read_text())
    smpc = data["scale_meters_per_coordinate"]["floor_01"]
    for s in ds:
        assert s.camera_height_m == pytest.approx(s.meta["m_per_unit"])
        assert 1.2 < s.camera_height_m < 1.7  # a real tripod height
        assert s.ceiling_height_m > s.camera_height_m + 0.5
        # metres per unit = this pano's floor_plan_transformation.scale x the floor's scale,
        # read here straight from the JSON (about 1.435 m on this tour, see its README)
        _, floor, complete, partial, pano_id = s.meta["pano"].split("/")
        raw_pano = data["merger"][floor][complete][partial][pano_id]
        unit = raw_pano["floor_plan_transformation"]["scale"] * data["scale_meters_per_coordinate"][floor]
        assert s.meta["m_per_unit"] == pytest.approx(unit, rel=1e-12)
        assert unit == pytest.approx(1.435, abs=5e-4)
        assert s.ceiling_height_m == pytest.approx(raw_pano["ceiling_height"] * unit, rel=1e-12)
    first = next(s for s in ds if s.name.endswith("pano_15"))
    pano = data["merger"]["floor_01"]["complete_room_01"]["partial_room_01"]["pano_15"]
    scale = pano["floor_plan_transformation"]["scale"] * smpc
    assert first.camera_height_m == pytest.approx(scale)
    raw = np.asarray(pano["layout_visible"]["vertices"]) * scale
    assert first.area_m2 == pytest.approx(abs(g.polygon_area(raw)))
    assert 10 < first.area_m2 < 20  # a bonus room of about 15.6 m2


def test_ground_truth_lines_up_with_zind_projection_of_corners(zind_root):
    """Our per-column boundaries vs ZInD's own corner projection, within half a pixel at 1024."""
    ds = open_dataset("zind", zind_root, selection="all", require_flat_ceiling=False)
    h = W // 2
    worst = 0.0
    for s in ds:
        unit = s.meta["m_per_unit"]
        verts = s.polygon_m / unit  # back to ZInD units (camera height 1)
        ceil_z = s.ceiling_height_m / unit - 1.0
        for x, y in verts:
            theta = np.arctan2(-x, y)
            u_zind = (theta + np.pi) / (2 * np.pi) * W  # ZInD: pixel edges at integers
            for z in (-1.0, ceil_z):
                r = np.sqrt(x * x + y * y + z * z)
                v_zind = (0.5 - np.arcsin(z / r) / np.pi) * h
                # ours: centre-based coordinates, boundary evaluated at the corner's exact column
                col = u_zind - 0.5
                depth = g.raycast_depth(s.polygon_m, g.col_to_lon(np.array([col]), W))[0]
                if depth < np.hypot(x, y) * unit * (1 - 1e-6):
                    continue  # the corner is hidden from this pano
                lat = g.depth_to_floor_lat(depth, s.camera_height_m) if z < 0 else g.depth_to_ceil_lat(
                    depth, s.camera_height_m, s.ceiling_height_m)
                worst = max(worst, abs(float(g.lat_to_row(lat, h)) + 0.5 - v_zind))
    assert worst < 0.5


def test_boundary_sits_on_image_edges(zind_root):
    """Real-image check of the whole convention chain: the annotated floor boundary (the
    foot of the baseboard) runs along strong vertical intensity changes, much stronger
    than 8-12 px above (plain wall) or below (floor)."""
    ds = open_dataset("zind", zind_root)
    ratios = []
    for s in ds:
        img = cv2.cvtColor(s.load_image(W), cv2.COLOR_RGB2GRAY).astype(np.float32)
        grad = np.abs(cv2.Sobel(cv2.GaussianBlur(img, (5, 5), 1.0), cv2.CV_32F, 0, 1, ksize=3))
        floor, _, _ = s.columns(W)
        rows = np.round(g.lat_to_row(floor, W // 2)).astype(int)
        profile = {o: float(np.mean(grad[np.clip(rows + o, 0, W // 2 - 1), np.arange(W)])) for o in range(-12, 13)}
        near = max(profile[o] for o in range(-4, 2))  # the boundary and the baseboard just above it
        away = np.mean([profile[o] for o in (*range(-12, -7), *range(8, 13))])
        ratios.append(near / away)
    # (a mirrored or rotated frame scores about half of the panos above 2)
    assert np.mean(np.array(ratios) > 2.0) >= 0.75, ratios


def test_columns_shapes_and_ranges(zind_root):
    s = open_dataset("zind", zind_root)[0]
    floor, ceil, depth = s.columns(256)
    assert floor.shape == ceil.shape == depth.shape == (256,)
    assert np.all(floor < 0) and np.all(ceil > 0) and np.all((depth > 0.1) & (depth < 20))
    img = s.load_image(256)
    assert img.shape == (128, 256, 3) and img.dtype == np.uint8


def test_bad_annotation_is_skipped_with_reason(zind_root, tmp_path):
    home = tmp_path / "zz"
    shutil.copytree(zind_root / "000" / "panos", home / "panos")
    data = json.loads((zind_root / "000" / "zind_data.json").read_text())
    room = data["merger"]["floor_01"]["complete_room_01"]["partial_room_01"]
    del room["pano_15"]["layout_visible"]["vertices"]  # broken annotation
    room["pano_14"]["layout_visible"]["vertices"] = [[0, 0], [1, 0]]  # degenerate polygon
    (home / "zind_data.json").write_text(json.dumps(data))
    ds = open_dataset("zind", tmp_path, selection="all", require_flat_ceiling=False)
    assert len(ds) == 17
    assert ds.skipped["bad annotation"] == 1 and ds.skipped["invalid polygon"] == 1
    reasons = dict(ds.skipped_items)
    assert "vertices" in reasons["zz/floor_01/complete_room_01/partial_room_01/pano_15"]
    assert "zind_data.json" in reasons["zz/floor_01/complete_room_01/partial_room_01/pano_15"]


def test_missing_top_level_key_names_file(tmp_path):
    (tmp_path / "h").mkdir()
    (tmp_path / "h" / "zind_data.json").write_text(json.dumps({"merger": {}}))
    with pytest.raises(ValueError, match=r"zind_data\.json.*scale_meters_per_coordinate"):
        open_dataset("zind", tmp_path)
    (tmp_path / "h" / "zind_data.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"zind_data\.json: not valid JSON"):
        open_dataset("zind", tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no zind_data.json"):
        open_dataset("zind", empty)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_dataset("zind", tmp_path / "nowhere")
