"""Camera model: deterministic draws, exposure in linear light, image-only augmentation."""

from __future__ import annotations

import numpy as np
import pytest

from u2rle.data.augment import AugmentConfig, augment
from u2rle.data.photometric import PhotometricConfig, photometric


def _pano(h: int = 64) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(40, 200, (h, 2 * h, 3), dtype=np.uint8)


def test_same_seed_same_image_and_shape():
    img = _pano()
    a = photometric(img, np.random.default_rng(5))
    b = photometric(img, np.random.default_rng(5))
    c = photometric(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_exposure_is_applied_in_linear_light_and_clips():
    img = np.full((32, 64, 3), 128, np.uint8)
    only_exposure = PhotometricConfig(exposure=(1.0, 1.0), white_balance=0.0, seam_gain=0.0, vignetting=(0, 0),
                                      nadir=0.0, blur=(0, 0), noise=(0, 0), p_jpeg=0.0)
    out = photometric(img, np.random.default_rng(0), only_exposure)
    # one stop up: 255 * (2 * (128/255)^2.2)^(1/2.2)
    expect = 255 * (2 * (128 / 255) ** 2.2) ** (1 / 2.2)
    assert np.all(np.abs(out.astype(float) - expect) <= 1.0)
    bright = photometric(np.full((32, 64, 3), 220, np.uint8), np.random.default_rng(0), only_exposure)
    assert np.all(bright == 255)  # a bright window clips


def test_nadir_blob_darkens_only_the_bottom():
    img = np.full((128, 256, 3), 180, np.uint8)
    cfg = PhotometricConfig(exposure=(0, 0), white_balance=0.0, seam_gain=0.0, vignetting=(0, 0), nadir=1.0,
                            nadir_deg=(10, 10), blur=(0, 0), noise=(0, 0), p_jpeg=0.0)
    out = photometric(img, np.random.default_rng(1), cfg)
    assert np.array_equal(out[:115], img[:115])  # rows above latitude -76 deg untouched
    assert out[-1].mean() < 70


def test_augment_switch_is_image_only_and_off_by_default():
    img = _pano()
    poly = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    off = augment(img, poly, (), AugmentConfig(), np.random.default_rng(3))
    on = augment(img, poly, (), AugmentConfig(photometric=True), np.random.default_rng(3))
    assert np.array_equal(off[1], on[1])  # the layout does not depend on the switch
    assert not np.array_equal(off[0], on[0]) and on[3].get("photometric")
    assert "photometric" not in off[3]


def test_config_is_checked():
    with pytest.raises(ValueError, match="exposure"):
        PhotometricConfig(exposure=(1.0, -1.0))
    with pytest.raises(ValueError, match="probability"):
        PhotometricConfig(nadir=2.0)
    with pytest.raises(ValueError, match="uint8"):
        photometric(np.zeros((10, 10, 3), np.float32), np.random.default_rng(0))
