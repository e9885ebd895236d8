"""Augmentations keep image and layout exactly consistent."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from u2rle import geometry as g
from u2rle.data import augment as A

W = 512
H = W // 2
ROOM = np.array([[-1.5, -1.0], [3.0, -1.0], [3.0, 1.0], [1.0, 1.0], [1.0, 4.5], [-1.5, 4.5]])  # an L
CAM, CEIL = 1.5, 2.7


def label_map(polygon, width=W, cam=CAM, ceil=CEIL):
    """0 ceiling, 1 wall, 2 floor, classified at pixel centres from the per-column GT."""
    floor, ceil_lat, _ = g.polygon_columns(polygon, width, cam, ceil)
    lat = g.row_to_lat(np.arange(width // 2), width // 2)[:, None]
    out = np.ones((width // 2, width), np.uint8)
    out[lat < floor[None]] = 2
    out[lat > ceil_lat[None]] = 0
    return out


def _compare_away_from_boundaries(a, b, ref):
    edge = cv2.dilate((cv2.Laplacian(ref.astype(np.float32), cv2.CV_32F) != 0).astype(np.uint8), np.ones((3, 3)))
    mask = edge == 0
    return float(np.mean(a[mask] == b[mask]))


@pytest.mark.parametrize("kx, kz", [(2.0, 1.0), (1.0, 2.0), (1.7, 0.6), (0.5, 0.5), (2.5, 2.5)])
def test_pano_stretch_matches_stretched_layout(kx, kz):
    img = label_map(ROOM)
    stretched = A.pano_stretch(img[..., None].repeat(3, 2), kx, kz, interpolation=cv2.INTER_NEAREST)[..., 0]
    expect = label_map(A.stretch_polygon(ROOM, kx, kz))
    assert stretched.shape == img.shape and stretched.dtype == img.dtype
    assert _compare_away_from_boundaries(stretched, expect, expect) > 0.999
    assert np.mean(stretched == expect) > 0.99


def test_stretch_axes_are_as_documented():
    # kx scales the axis through the image centre (+y): the wall straight ahead moves away,
    # the walls at +-90 deg stay put; kz does the opposite.
    d0 = g.raycast_depth(A.stretch_polygon(ROOM, 2.0, 1.0), np.array([0.0, np.pi / 2]))
    d1 = g.raycast_depth(ROOM, np.array([0.0, np.pi / 2]))
    assert d0[0] == pytest.approx(2 * d1[0]) and d0[1] == pytest.approx(d1[1])
    img = label_map(ROOM)[..., None].repeat(3, 2)
    out = A.pano_stretch(img, 2.0, 1.0, cv2.INTER_NEAREST)[..., 0]
    centre, side = W // 2, 3 * W // 4  # columns at lon ~0 and ~+90 deg
    assert (out[:, centre] == 2).sum() > (img[:, centre, 0] == 2).sum() + 5  # farther wall: boundary nearer the horizon
    assert abs(int((out[:, side] == 2).sum()) - int((img[:, side, 0] == 2).sum())) <= 1


def test_stretch_identity_and_errors():
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(A.pano_stretch(img, 1.0, 1.0), img)
    with pytest.raises(ValueError, match="positive"):
        A.pano_stretch(img, 0.0, 1.0)
    with pytest.raises(ValueError, match="2:1"):
        A.pano_stretch(img[:, :300], 1.2, 1.0)


def test_stretch_then_inverse_is_close_to_identity():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    back = A.pano_stretch(A.pano_stretch(img, 1.6, 0.8), 1 / 1.6, 1 / 0.8)
    inner = slice(H // 8, -H // 8)  # away from the poles, where resampling is coarsest
    assert np.mean(np.abs(back[inner].astype(int) - img[inner].astype(int))) < 3.0


@pytest.mark.parametrize("shift", [0, 1, 37, W // 2])
def test_roll_is_exact(shift):
    img = label_map(ROOM)
    expect = label_map(A.roll_polygon(ROOM, shift, W))
    assert np.mean(A.roll_image(img, shift) == expect) > 0.998


def test_flip_is_exact():
    img = label_map(ROOM)
    flipped_poly = A.flip_polygon(ROOM)
    assert g.polygon_area(flipped_poly) > 0  # still counter-clockwise
    np.testing.assert_array_equal(A.flip_image(img), label_map(flipped_poly))
    d = g.raycast_depth(ROOM, g.column_lons(W))
    np.testing.assert_allclose(g.raycast_depth(flipped_poly, g.column_lons(W)), d[::-1], rtol=1e-9)


def test_gamma_lut():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, 2)
    out = A.gamma_image(img, 2.0)
    assert out[0, 0, 0] == 0 and out[-1, -1, 0] == 255
    assert out[8, 0, 0] == round(255 * (128 / 255) ** 2)


def test_augment_draws_are_seeded_and_exact():
    img = label_map(ROOM)[..., None].repeat(3, 2) * 100
    cfg = A.AugmentConfig.for_stage("initial")
    a = A.augment(img, ROOM, (), cfg, np.random.default_rng(5))
    b = A.augment(img, ROOM, (), cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert {"kx", "kz", "roll"} <= set(a[3])
    nogamma = A.AugmentConfig(stretch="both", gamma=False)
    out_img, out_poly, _, params = A.augment(img, ROOM, (), nogamma, np.random.default_rng(7))
    labels = np.round(out_img[..., 0] / 100.0).astype(np.uint8)
    assert np.mean(labels == label_map(out_poly)) > 0.99


def test_stage_ranges():
    init = A.AugmentConfig.for_stage("initial")
    ref = A.AugmentConfig.for_stage("refine")
    assert (init.stretch, init.stretch_min, init.stretch_max) == ("both", 1.0, 2.0)
    assert (ref.stretch, ref.stretch_min, ref.stretch_max) == ("outward", 1.0, 2.5)
    rng = np.random.default_rng(0)
    img = label_map(ROOM)[..., None].repeat(3, 2)
    ks = [A.augment(img, ROOM, (), ref, rng)[3] for _ in range(40)]
    assert all(1.0 <= k["kx"] <= 2.5 and 1.0 <= k["kz"] <= 2.5 for k in ks)  # outward only
    ks = [A.augment(img, ROOM, (), init, rng)[3] for _ in range(40)]
    assert any(k["kx"] < 1 for k in ks) and any(k["kx"] > 1 for k in ks)
    assert all(0.5 <= k["kx"] <= 2.0 for k in ks)
    with pytest.raises(ValueError, match="stretch range"):
        A.AugmentConfig(stretch_min=2.0, stretch_max=1.0)
