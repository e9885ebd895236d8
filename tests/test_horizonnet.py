"""HorizonNet corner format: reading, writing, round trips and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from u2rle import geometry as g
from u2rle.data import LayoutSample, open_dataset
from u2rle.data.horizonnet import corners_to_layout, image_size, read_label_cor, write_horizonnet

W = 256


class _Flat:
    """A picklable renderer of a flat grey panorama (the tests need only the geometry)."""

    def __call__(self, width: int) -> np.ndarray:
        return np.full((width // 2, width, 3), 128, np.uint8)


def _sample(poly, name, cam=1.6, ceil=2.8):
    return LayoutSample(None, cam, ceil, g.validate_polygon(np.asarray(poly, float)), name=name, render=_Flat())


ROOMS = {
    "box": [[-2, -1], [3, -1], [3, 4], [-2, 4]],
    "ell": [[-1, -1], [4, -1], [4, 1], [1, 1], [1, 4], [-1, 4]],
    "hidden": [[-1, -1], [1, -1], [1, 1], [3, 1], [3, 4], [-1, 4]],  # one wall occluded
}


def _write_lines(path, rows):
    path.write_text("".join(f"{x} {y}\n" for x, y in rows))


def test_round_trip_through_files(tmp_path):
    samples = [_sample(p, n) for n, p in ROOMS.items()]
    assert write_horizonnet(samples, tmp_path, W) == 3
    assert sorted(p.name for p in (tmp_path / "img").iterdir()) == ["box.png", "ell.png", "hidden.png"]
    back = {s.name: s for s in open_dataset("horizonnet", tmp_path, camera_height=1.6)}
    assert set(back) == set(ROOMS)
    for s in samples:
        b = back[s.name]
        assert b.ceiling_height_m == pytest.approx(2.8, abs=1e-3)
        # the per-column ground truth survives the trip (3 decimals of a pixel in the file)
        np.testing.assert_allclose(b.columns(W)[2], s.columns(W)[2], rtol=2e-3)
    np.testing.assert_allclose(abs(g.polygon_area(back["box"].polygon_m)), 25.0, rtol=1e-3)
    # the occluded room comes back as what the camera sees: 6 corners, with the grazing step
    assert len(back["hidden"].polygon_m) == 6


def test_label_lines_are_ceiling_then_floor_left_to_right(tmp_path):
    write_horizonnet([_sample(ROOMS["box"], "box")], tmp_path, W)
    cor = read_label_cor(tmp_path / "label_cor" / "box.txt", W)
    assert cor.shape == (4, 2, 2)
    assert np.all(np.diff(cor[:, 1, 0]) > 0)
    assert np.all(cor[:, 0, 1] < W / 4 - 0.5) and np.all(cor[:, 1, 1] > W / 4 - 0.5)
    # corner (3, 4) of the box: lon atan2(-3, 4), floor at depth 5 m for a 1.6 m camera
    col = g.lon_to_col(np.arctan2(-3.0, 4.0), W)
    i = int(np.argmin(np.abs(cor[:, 1, 0] - col)))
    assert cor[i, 1, 0] == pytest.approx(col, abs=1e-3)
    assert cor[i, 1, 1] == pytest.approx(g.lat_to_row(g.depth_to_floor_lat(5.0, 1.6), W // 2), abs=1e-3)


def test_corners_to_layout_by_hand():
    # four corners at lon -135, -45, 45, 135 deg and 45 deg below the horizon: a 2x2 m square
    h = W // 2
    lons = np.deg2rad([-135, -45, 45, 135])
    x = g.lon_to_col(lons, W)
    cor = np.stack([np.stack([x, np.full(4, g.lat_to_row(np.arctan(1.0 / np.sqrt(2)), h))], 1),
                    np.stack([x, np.full(4, g.lat_to_row(-np.pi / 4, h))], 1)], 1)
    poly, ceil = corners_to_layout(cor, W, camera_height_m=np.sqrt(2))
    assert abs(g.polygon_area(poly)) == pytest.approx(4.0)
    assert ceil == pytest.approx(np.sqrt(2) + 1.0)


def test_odd_number_of_lines_names_the_file(tmp_path):
    p = tmp_path / "room.txt"
    _write_lines(p, [(10, 50), (10, 80), (60, 50), (60, 80), (120, 50)])
    with pytest.raises(ValueError, match=r"room\.txt: odd number of corner lines"):
        read_label_cor(p)


def test_bad_lines_are_reported(tmp_path):
    p = tmp_path / "r.txt"
    p.write_text("10 50\n10 eighty\n")
    with pytest.raises(ValueError, match=r"r\.txt:2"):
        read_label_cor(p)
    _write_lines(p, [(10, 50), (40, 80), (60, 50), (60, 80), (120, 50), (120, 80)])
    with pytest.raises(ValueError, match="differ"):
        read_label_cor(p, 256)
    _write_lines(p, [(10, 90), (10, 80), (60, 50), (60, 80), (120, 50), (120, 80)])
    with pytest.raises(ValueError, match="not above"):
        read_label_cor(p)


def test_dataset_skips_and_counts_bad_samples(tmp_path):
    write_horizonnet([_sample(ROOMS["box"], "good"), _sample(ROOMS["ell"], "odd")], tmp_path, W)
    lines = (tmp_path / "label_cor" / "odd.txt").read_text().splitlines()
    (tmp_path / "label_cor" / "odd.txt").write_text("\n".join(lines[:-1]) + "\n")
    (tmp_path / "label_cor" / "orphan.txt").write_text("1 2\n1 3\n")
    cv2.imwrite(str(tmp_path / "img" / "square.png"), np.zeros((64, 64, 3), np.uint8))
    (tmp_path / "label_cor" / "square.txt").write_text("1 2\n1 3\n")
    ds = open_dataset("horizonnet", tmp_path)
    assert [s.name for s in ds] == ["good"]
    assert ds.skipped == {"bad label": 1, "missing image": 1, "not 2": 1}
    assert any("odd number" in r for _, r in ds.skipped_items)


def test_split_folders(tmp_path):
    write_horizonnet([_sample(ROOMS["box"], "a")], tmp_path / "train", W)
    write_horizonnet([_sample(ROOMS["ell"], "b")], tmp_path / "valid", W)
    assert [s.name for s in open_dataset("horizonnet", tmp_path, split="val")] == ["b"]
    assert [s.name for s in open_dataset("horizonnet", tmp_path, split="train")] == ["a"]
    assert len(open_dataset("horizonnet", tmp_path)) == 2
    with pytest.raises(FileNotFoundError, match="test"):
        open_dataset("horizonnet", tmp_path, split="test")


def test_image_size_from_headers(tmp_path):
    img = np.zeros((40, 80, 3), np.uint8)
    for ext in (".png", ".jpg"):
        cv2.imwrite(str(tmp_path / f"x{ext}"), img)
        assert image_size(tmp_path / f"x{ext}") == (80, 40)
