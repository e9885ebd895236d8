"""The torch training-target dataset: shapes, exactness, determinism, workers, bad samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from u2rle import geometry as g
from u2rle.data import LayoutSample, open_dataset
from u2rle.data.augment import AugmentConfig
from u2rle.data.targets import LayoutTargets


class _Stripes:
    """Picklable renderer: a panorama whose pixel values encode the row (to detect flips/rolls)."""

    def __call__(self, width: int) -> np.ndarray:
        h = width // 2
        col = (np.arange(width) * 255 // width).astype(np.uint8)
        img = np.zeros((h, width, 3), np.uint8)
        img[..., 0] = col[None]
        img[..., 1] = (np.arange(h) * 255 // h).astype(np.uint8)[:, None]
        return img


class _Broken:
    def __call__(self, width: int) -> np.ndarray:
        raise ValueError("broken.png: not a readable image")


def _samples(n=6, broken=()):
    out = []
    for i in range(n):
        poly = np.array([[-1.0 - i * 0.3, -1.0], [2.0, -1.0 - 0.1 * i], [2.0, 3.0], [-1.0 - i * 0.3, 3.0]])
        out.append(LayoutSample(None, 1.5, 2.8, g.validate_polygon(poly), name=f"s{i}",
                                render=_Broken() if i in broken else _Stripes()))
    return out


def test_item_shapes_and_exact_targets():
    ds = LayoutTargets(_samples(), 256)
    it = ds[2]
    assert it["image"].shape == (3, 128, 256) and it["image"].dtype == torch.uint8
    for k in ("floor", "ceil", "depth", "corner"):
        assert it[k].shape == (256,) and it[k].dtype == torch.float32
    assert it["valid"].dtype == torch.bool and bool(it["valid"].all())
    floor, ceil, depth = _samples()[2].columns(256)
    np.testing.assert_allclose(it["floor"].numpy(), floor, atol=1e-6)
    np.testing.assert_allclose(it["depth"].numpy(), depth, rtol=1e-6)
    assert it["corner"].max() <= 1.0 and it["corner"].min() > 0
    assert int((it["corner"] >= 0.96**0.5).sum()) >= 4  # a column within half a column of each corner


def test_augmented_targets_follow_the_image():
    # with only a roll, the image's column code and the depth target shift together
    cfg = AugmentConfig(flip=False, roll=True, gamma=False, stretch="none")
    ds = LayoutTargets(_samples(), 256, augment_cfg=cfg, seed=3)
    plain = LayoutTargets(_samples(), 256)
    a, p = ds[1], plain[1]
    shift = int(np.argmin(np.abs(a["image"][0, 0].numpy().astype(int) - int(p["image"][0, 0, 0]))))
    np.testing.assert_allclose(a["depth"].numpy(), np.roll(p["depth"].numpy(), shift), rtol=1e-5)


def test_deterministic_by_seed_epoch_index_and_workers():
    cfg = AugmentConfig.for_stage("refine")
    ds = LayoutTargets(_samples(), 128, augment_cfg=cfg, seed=11)
    first = [ds[i]["depth"] for i in range(len(ds))]
    again = [ds[i]["depth"] for i in reversed(range(len(ds)))][::-1]
    for a, b in zip(first, again, strict=True):
        torch.testing.assert_close(a, b)
    ds.set_epoch(1)
    assert not torch.allclose(ds[0]["depth"], first[0])
    ds.set_epoch(0)
    loader = DataLoader(ds, batch_size=3, num_workers=2, shuffle=False)
    batched = torch.cat([b["depth"] for b in loader])
    torch.testing.assert_close(batched, torch.stack(first))
    other = LayoutTargets(_samples(), 128, augment_cfg=cfg, seed=12)
    assert not torch.allclose(other[0]["depth"], first[0])


def test_bad_sample_is_skipped_and_counted():
    ds = LayoutTargets(_samples(broken=(2,)), 128)
    it = ds[2]
    assert int(it["index"]) == 3 and int(it["skipped"]) == 1
    assert "s2" in ds.failures and "broken.png" in ds.failures["s2"]
    strict = LayoutTargets(_samples(broken=(2,)), 128, skip_bad=False)
    with pytest.raises(ValueError, match="broken.png"):
        strict[2]


def test_far_walls_beyond_max_depth_are_masked():
    poly = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 80.0], [-1.0, 80.0]])  # a 80 m corridor
    s = LayoutSample(None, 1.5, 2.8, g.validate_polygon(poly), name="corridor", render=_Stripes())
    it = LayoutTargets([s], 256)[0]
    assert not bool(it["valid"].all()) and bool(it["valid"].any())
    assert torch.isfinite(it["depth"]).all() and torch.isfinite(it["floor"]).all()


def test_real_zind_sample_targets(zind_root):
    ds = LayoutTargets(open_dataset("zind", zind_root), 256, augment_cfg=AugmentConfig.for_stage("initial"))
    it = ds[0]
    assert bool(it["valid"].all())
    assert torch.all(it["floor"] < 0) and torch.all(it["ceil"] > 0)
    assert 1.2 < float(it["camera_height"]) < 1.7
