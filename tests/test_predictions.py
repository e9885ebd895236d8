"""PredictionSet: validation, save/load round trip, fingerprint, subset, construction from samples."""

from __future__ import annotations

import numpy as np
import pytest

from u2rle.data.sample import LayoutSample
from u2rle.predictions import PredictionSet, synthetic_prediction_set

_ARRAYS = (
    "camera_height_m",
    "ceiling_height_m",
    "gt_floor_lat",
    "gt_ceil_lat",
    "gt_depth_m",
    "valid",
    "init_floor_lat",
    "init_sigma_lat",
    "init_ceil_lat",
    "init_depth_m",
    "ref_floor_lat",
    "ref_ceil_lat",
    "ref_depth_m",
)


def _assert_same(a: PredictionSet, b: PredictionSet) -> None:
    assert a.width == b.width
    assert a.names.tolist() == b.names.tolist()
    for name in _ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert len(a.gt_polygons) == len(b.gt_polygons)
    for p, q in zip(a.gt_polygons, b.gt_polygons, strict=True):
        np.testing.assert_array_equal(p, q)


def test_round_trip(tmp_path):
    pset = synthetic_prediction_set(n=5, width=64, seed=1)
    path = pset.save(tmp_path / "preds.npz")
    back = PredictionSet.load(path)
    _assert_same(pset, back)
    assert back.meta == pset.meta
    assert back.fingerprint == pset.fingerprint
    with np.load(path, allow_pickle=False) as z:  # readable without pickles
        assert "gt_polygon_offsets" in z.files


def test_round_trip_without_refinement(tmp_path):
    pset = synthetic_prediction_set(n=3, width=32, seed=2, refinement=False)
    assert not pset.has_refinement
    back = PredictionSet.load(pset.save(tmp_path / "p.npz", compress=True))
    _assert_same(pset, back)


def test_fingerprint_and_subset():
    pset = synthetic_prediction_set(n=6, width=32, seed=0)
    fp = pset.fingerprint
    sub = pset.subset([4, 1])
    assert len(sub) == 2 and sub.names.tolist() == [pset.names[4], pset.names[1]]
    np.testing.assert_array_equal(sub.init_floor_lat[1], pset.init_floor_lat[1])
    assert sub.fingerprint != fp
    assert pset.subset(np.arange(6)).fingerprint == fp
    pset.init_floor_lat[0, 0] += 1e-6
    assert pset.fingerprint != fp
    mask = np.zeros(6, dtype=bool)
    mask[2] = True
    assert pset.subset(mask).names.tolist() == [pset.names[2]]


def test_validation():
    pset = synthetic_prediction_set(n=2, width=32, seed=0)
    with pytest.raises(ValueError, match="init_floor_lat"):
        PredictionSet(**{**_fields(pset), "init_floor_lat": np.zeros((2, 16))})
    with pytest.raises(ValueError, match="gt_polygons"):
        PredictionSet(**{**_fields(pset), "gt_polygons": pset.gt_polygons[:1]})
    with pytest.raises(ValueError, match="ref_floor_lat"):
        PredictionSet(**{**_fields(pset), "ref_floor_lat": None})


def _fields(pset: PredictionSet) -> dict:
    from dataclasses import fields

    return {f.name: getattr(pset, f.name) for f in fields(pset)}


def test_from_samples():
    square = np.array([[-2, -2], [3, -2], [3, 4], [-2, 4]], dtype=float)
    samples = [
        LayoutSample(None, 1.6, 2.8, square, name="a"),
        LayoutSample(None, 1.5, 3.0, square * 2, name="b"),
    ]
    w = 64
    zeros = np.zeros((2, w))
    pset = PredictionSet.from_samples(samples, w, init_floor_lat=zeros - 0.5, init_sigma_lat=zeros + 0.01)
    assert pset.names.tolist() == ["a", "b"]
    assert pset.valid.all()
    floor, _, depth = samples[1].columns(w)
    np.testing.assert_allclose(pset.gt_depth_m[1], depth)
    np.testing.assert_allclose(pset.gt_floor_lat[1], floor)
    with pytest.raises(TypeError):
        PredictionSet.from_samples(samples, w, init_floor_lat=zeros, init_sigma_lat=zeros, bogus=zeros)
