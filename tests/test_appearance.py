"""Appearance bank from the real ZInD sample: determinism, metric placement, leak protection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from u2rle import geometry
from u2rle.data import open_spec
from u2rle.data.appearance import (
    WALL_PX_PER_M,
    AppearanceBank,
    AppearanceLeak,
    build_bank,
    check_disjoint,
    floor_edge_contrast,
    open_bank,
    room_id,
    unwrap_wall,
)
from u2rle.data.render import RealLook, Room, Style, render_room, wall_hits
from u2rle.data.synthetic import open_synthetic

from .conftest import zind_sample_root

SAMPLE = zind_sample_root()  # the suite's one rule: $U2RLE_ZIND_SAMPLE, else ../shared/data/zind_sample
needs_sample = pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"ZInD sample not found at {SAMPLE}; "
                                  "set U2RLE_ZIND_SAMPLE to a ZInD folder")
# the by-room split of the accuracy study: train rooms 01, 02, 05, 07; test room 06
OPTS = "selection=all;require_flat_ceiling=false;val_fraction=0.15;test_fraction=0.35;split_seed=2"
SOURCE = f"zind:{SAMPLE};{OPTS}"
ROOM = "000/floor_01/complete_room_01"  # the bonus room: a plain rectangle


@needs_sample
def test_bank_is_deterministic_and_cached(tmp_path: Path):
    a = build_bank(SOURCE, "train", [ROOM])
    b, path = open_bank(SOURCE, "train", [ROOM], tmp_path)
    assert a.key == b.key and path == tmp_path / f"{a.key}.npz" and path.is_file()
    assert a.counts() == b.counts() and a.counts()["walls"] >= 4
    for kind in AppearanceBank.KINDS:
        for x, y in zip(getattr(a, kind), getattr(b, kind), strict=True):
            assert x.dtype == np.uint8 and np.array_equal(x, y)
    again = AppearanceBank.load(path)
    assert again.rooms == (ROOM,) and again.wall_info == a.wall_info
    # walls span the room's full height at the bank's density
    s = open_spec(f"zind:{SAMPLE},{OPTS.replace(';', ',')}", split="train")
    hc = next(x.ceiling_height_m for x in s if room_id(x) == ROOM)
    assert all(abs(w.shape[0] - hc * WALL_PX_PER_M) <= 1 for w in a.walls)
    # another room set is another bank
    assert build_bank(SOURCE, "train", ["000/floor_01/complete_room_07"]).key != a.key


def test_unwrap_wall_reads_the_pixels_the_geometry_names():
    # a synthetic panorama whose colour encodes longitude (red) and latitude (green)
    h, w = 256, 512
    cols = geometry.column_lons(w)
    lats = geometry.row_to_lat(np.arange(h), h)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.round((cols + np.pi) / (2 * np.pi) * 255)[None, :]
    img[..., 1] = np.round((lats + np.pi / 2) / np.pi * 255)[:, None]
    a, b = np.array([-1.0, 2.0]), np.array([1.0, 2.0])  # a wall 2 m ahead, 2 m wide
    tex = unwrap_wall(img, a, b, 1.5, 0.0, 2.5, px_per_m=16)
    assert tex.shape == (40, 32, 3)
    # texel (row 20, col 16): x = -1 + 16.5/16, height 2.5 - 20.5/16 (1.22 m, below the camera)
    x, z = -1.0 + 16.5 / 16, 2.5 - 20.5 / 16
    lon, lat = np.arctan2(-x, 2.0), np.arctan2(z - 1.5, np.hypot(x, 2.0))
    assert abs(int(tex[20, 16, 0]) - (lon + np.pi) / (2 * np.pi) * 255) <= 1.5
    assert abs(int(tex[20, 16, 1]) - (lat + np.pi / 2) / np.pi * 255) <= 1.5


@needs_sample
def test_rendered_room_reproduces_its_own_walls(tmp_path: Path):
    """The sample room's own layout, camera and walls re-rendered from the bank = the photo."""
    bank, path = open_bank(SOURCE, "train", [ROOM], tmp_path)
    samples = [s for s in open_spec(f"zind:{SAMPLE},{OPTS.replace(';', ',')}", split="train") if room_id(s) == ROOM]
    sample = next(s for s in samples if s.name == bank.wall_info[0]["pano"])
    poly = np.asarray(sample.polygon_m)
    walls = []
    for e in range(len(poly)):
        runs = [(i, w) for i, w in enumerate(bank.wall_info) if w["pano"] == sample.name and w["edge"] == e]
        i, info = max(runs, key=lambda r: r[1]["s1"] - r[1]["s0"]) if runs else (-1, {"s0": 0.0})
        walls.append((i, info["s0"]))
    style = Style(ambient_ao=0.0, exposure=1.0, white_balance=(1.0, 1.0, 1.0))

    def render(shift: float) -> np.ndarray:
        look = RealLook(str(path), tuple((i, s0 + shift) for i, s0 in walls), gain=1.0)
        room = Room(poly, sample.camera_height_m, sample.ceiling_height_m, style=style, real=look)
        return render_room(room, 1024, degrade=False).astype(np.float32)

    photo = sample.load_image(1024).astype(np.float32)
    floor_lat, ceil_lat, _ = sample.columns(1024)
    rows = np.arange(512)[:, None]
    lat = geometry.row_to_lat(rows, 512)
    # wall pixels of the columns that see a kept run, away from the boundaries
    _, edge, u = wall_hits(poly, geometry.lon_to_dir(geometry.column_lons(1024)))
    lengths = np.linalg.norm(np.roll(poly, -1, 0) - poly, axis=1)
    s_col = u * lengths[edge]
    covered = np.zeros(1024, bool)
    for i, w in enumerate(bank.wall_info):
        if w["pano"] == sample.name and walls[w["edge"]][0] == i:
            covered |= (edge == w["edge"]) & (s_col > w["s0"] + 0.05) & (s_col < w["s1"] - 0.05)
    margin = np.radians(1.5)
    mask = (lat < ceil_lat[None, :] - margin) & (lat > floor_lat[None, :] + margin) & covered[None, :]
    assert mask.sum() > 20000, "the sample room should show plenty of wall"
    err = np.abs(render(0.0) - photo).mean(axis=2)[mask].mean()
    err_shifted = np.abs(render(0.4) - photo).mean(axis=2)[mask].mean()
    print(f"wall reproduction error {err:.2f}, shifted {err_shifted:.2f} (8-bit levels)")
    assert err < 6.0, err  # two bilinear resamplings of the same pixels
    assert err_shifted > 1.5 * err + 2.0, (err, err_shifted)  # a 40 cm misplacement is visible


@needs_sample
def test_protocol_refuses_a_bank_that_sees_the_test_rooms(tmp_path: Path):
    spec = f"zind:{SAMPLE},{OPTS.replace(';', ',')}"
    test_rooms = check_disjoint(build_bank(SOURCE, "train").rooms, spec)  # training rooms only: fine
    assert "000/floor_01/complete_room_06" in test_rooms
    with pytest.raises(AppearanceLeak, match="complete_room_06"):
        open_synthetic(n=4, appearance=SOURCE, appearance_split="all", holdout=SOURCE,
                       appearance_cache=str(tmp_path))
    with pytest.raises(AppearanceLeak, match="complete_room_06"):
        open_synthetic(n=4, appearance=SOURCE, appearance_rooms="000/floor_01/complete_room_06",
                       appearance_split="all", holdout=SOURCE, appearance_cache=str(tmp_path))
    ds = open_synthetic(n=4, appearance=SOURCE, holdout=SOURCE, appearance_cache=str(tmp_path))
    assert set(ds.appearance_rooms).isdisjoint(test_rooms) and ds.appearance_rooms
    with pytest.raises(ValueError, match="no usable pano"):
        open_synthetic(n=4, appearance=SOURCE, appearance_rooms="000/floor_01/complete_room_06",
                       appearance_cache=str(tmp_path))  # a test room is not in the training split


@needs_sample
def test_spec_options_and_ratio(tmp_path: Path):
    spec = (f"synthetic:n=60,seed=0,appearance={SOURCE},appearance_ratio=0.5,"
            f"appearance_cache={tmp_path}")
    ds = open_spec(spec)
    real = [ds.room(i)[0].real is not None for i in range(60)]
    assert 18 <= sum(real) <= 42
    plain = open_synthetic(n=60, seed=0)
    for i in range(0, 60, 7):  # the bank never changes a room's geometry or its ground truth
        a, b = ds[i], plain[i]
        assert np.array_equal(a.polygon_m, b.polygon_m)
        assert np.array_equal(a.columns(256)[2], b.columns(256)[2])
        assert a.meta["furniture"] == b.meta["furniture"]
    img = ds[int(np.argmax(real))].load_image(256)
    assert img.shape == (128, 256, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError, match="appearance_ratio"):
        open_synthetic(n=4, appearance=SOURCE, appearance_ratio=1.5, appearance_cache=str(tmp_path))
    with pytest.raises(ValueError, match="zind:PATH or horizonnet:PATH"):
        open_synthetic(n=4, appearance="synthetic:n=3", appearance_cache=str(tmp_path))


def test_home_clutter_hides_the_floor_line_but_never_moves_the_ground_truth():
    home = open_synthetic(n=24, seed=3, clutter="home")
    basic = open_synthetic(n=24, seed=3)
    empty = open_synthetic(n=24, seed=3, furniture=False, clutter="home")
    kinds: set[str] = set()
    hidden = []
    for i in range(24):
        a, b, c = home[i], basic[i], empty[i]
        assert np.array_equal(a.polygon_m, b.polygon_m) and np.array_equal(a.polygon_m, c.polygon_m)
        assert a.occluders_m == () and a.camera_height_m == b.camera_height_m
        kinds |= set(a.meta["furniture"])
        # the label map is the layout (from geometry), whatever stands in front of it
        labels = a.render.labels(256)
        floor_lat, ceil_lat, _ = a.columns(256)
        lat = geometry.row_to_lat(np.arange(128), 128)[:, None]
        expect = np.where(lat < floor_lat[None, :], 2, np.where(lat > ceil_lat[None, :], 0, 1))
        assert np.array_equal(labels, expect)
        furn = a.render.labels(256, furniture=True)
        row = np.clip(np.round(geometry.lat_to_row(floor_lat, 128)).astype(int) - 1, 0, 127)
        hidden.append(np.mean(furn[row, np.arange(256)] == 3))
    assert {"kitchen_run", "shelf", "rug"} & kinds and len(kinds) >= 5
    # home clutter hides more of the floor line than the basic furniture does
    basic_hidden = np.mean([np.mean(basic[i].render.labels(256, furniture=True)[
        np.clip(np.round(geometry.lat_to_row(basic[i].columns(256)[0], 128)).astype(int) - 1, 0, 127),
        np.arange(256)] == 3) for i in range(24)])
    assert np.mean(hidden) > basic_hidden + 0.03, (np.mean(hidden), basic_hidden)


def test_floor_edge_contrast_finds_a_drawn_line():
    h, w = 128, 256
    img = np.full((h, w, 3), 200, np.uint8)
    floor_lat = np.full(w, -0.5)
    row = geometry.lat_to_row(floor_lat, h)
    img[int(np.round(row[0])):, : w // 2] = 60  # an edge on the left half only
    c = floor_edge_contrast(img, floor_lat)
    assert np.all(c[: w // 2 - 4] > 200) and np.all(c[w // 2 + 4 :] < 1)


def test_real_recipes_load_and_keep_the_protocol():
    from pipelines.space import load_space

    root = Path(__file__).resolve().parents[1]
    pre = load_space(root / "search_spaces" / "real_pretrain.yaml").trial_config()
    ft = load_space(root / "search_spaces" / "real_finetune.yaml").trial_config()
    data = pre.stage_config("initial").data
    assert "appearance=zind:" in data and "holdout=zind:" in data and pre.stage_config("initial").width == 512
    assert "appearance_split=all" not in data and "appearance_rooms" not in data  # training rooms only
    assert ft.stage_config("refine").init_checkpoint and ft.test and ft.stage_config("initial").augment.photometric
    assert ft.stage_config("initial").data.startswith("zind:") and "split_seed=2" in ft.stage_config("initial").data


def test_bank_from_a_horizonnet_folder(tmp_path: Path):
    from u2rle.data.horizonnet import write_horizonnet

    rooms = open_synthetic(n=2, seed=5, furniture=False)
    write_horizonnet(list(rooms), tmp_path / "hn", 512)
    bank, _ = open_bank(f"horizonnet:{tmp_path / 'hn'}", "all", None, tmp_path / "cache")
    assert bank.counts()["walls"] >= 2 and bank.counts()["doors"] == 0  # the format has no openings
    assert len(bank.rooms) == 2 and len(bank.panos) == 2


@needs_sample
def test_real_camera_and_bank_are_part_of_the_render_key(tmp_path: Path):
    plain = open_synthetic(n=2, seed=0, cache_dir=str(tmp_path / "r"))
    cam = open_synthetic(n=2, seed=0, camera="real", cache_dir=str(tmp_path / "r"))
    real = open_synthetic(n=2, seed=0, appearance=SOURCE, appearance_ratio=1.0, cache_dir=str(tmp_path / "r"),
                          appearance_cache=str(tmp_path / "bank"))
    paths = {ds[0].render.cache_path(256) for ds in (plain, cam, real)}
    assert len(paths) == 3  # three different pictures of one room, cached apart
    a, b = cam[0].load_image(256), open_synthetic(n=2, seed=0, camera="real")[0].load_image(256)
    assert np.array_equal(a, b) and not np.array_equal(a, plain[0].load_image(256))
    assert np.array_equal(cam[0].render.labels(256), plain[0].render.labels(256))
    with pytest.raises(ValueError, match="camera"):
        open_synthetic(n=2, camera="fisheye")
    with pytest.raises(ValueError, match="clutter"):
        open_synthetic(n=2, clutter="hoarder")
