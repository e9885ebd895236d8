"""Metrics against hand-computed values: bins, IoU, 3D IoU, areas, calibration, the evaluator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from u2rle import geometry
from u2rle.merge import MergePolicy
from u2rle.metrics import (
    MAX_DEPTH_M,
    LayoutEvaluator,
    area_error,
    depth_bin_labels,
    depth_error_by_bin,
    depth_rmse_delta1,
    estimate_ceiling_height_m,
    evaluate_predictions,
    floor_pixel_error,
    iou_2d,
    iou_3d,
    metric_names,
    polygon_iou,
    sigma_calibration,
    star_polygon,
)
from u2rle.predictions import synthetic_prediction_set

SQUARE = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
L_ROOM = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)  # 2x2 minus a 1x1 corner
BIG_SQUARE = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], dtype=float)


# ---------------------------------------------------------------------------- bins
def test_bin_edges():
    d = np.array([0.0, 0.5, 0.999, 1.0, 1.5, 8.999, 9.0, 9.5, 30.0, np.inf, -1.0, np.nan])
    assert depth_bin_labels(d).tolist() == [1, 1, 1, 2, 2, 9, 10, 10, 10, 0, 0, 0]


def test_perfect_prediction_bins_are_zero_with_counts():
    gt = np.array([0.5, 1.0, 1.2, 2.5, 9.5, 30.0, 12.0])
    table = depth_error_by_bin(gt.copy(), gt)
    assert set(table) == set(range(1, 11))
    counts = {k: c for k, (_, c) in table.items()}
    assert counts == {1: 1, 2: 2, 3: 1, 4: 0, 5: 0, 6: 0, 7: 0, 8: 0, 9: 0, 10: 3}
    for err, c in table.values():
        if c:
            assert err == 0.0
        else:
            assert math.isnan(err)


def test_bins_non_finite_predictions_are_clipped_not_nan():
    gt = np.array([3.0, 3.0, 3.0])
    pred = np.array([np.inf, np.nan, 100.0])
    err, count = depth_error_by_bin(pred, gt)[4]
    assert count == 3 and err == pytest.approx(MAX_DEPTH_M - 3.0)
    err, _ = depth_error_by_bin(pred, gt, max_depth_m=20.0)[4]
    assert err == pytest.approx(17.0)


def test_bins_respect_valid_and_pool_errors():
    gt = np.array([[1.5, 1.5, 1.5], [1.5, 5.5, 5.5]])
    pred = gt + np.array([[0.1, 0.2, 0.3], [0.4, 1.0, 2.0]])
    valid = np.array([[True, True, True], [False, True, True]])
    t = depth_error_by_bin(pred, gt, valid)
    assert t[2] == (pytest.approx(0.2), 3)
    assert t[6] == (pytest.approx(1.5), 2)


# ---------------------------------------------------------------------------- 2D / 3D IoU, area
def test_iou_unit_squares():
    assert iou_2d(SQUARE, SQUARE) == pytest.approx(1.0)
    assert iou_2d(SQUARE + [0.5, 0.0], SQUARE) == pytest.approx(0.5 / 1.5)
    assert iou_2d(SQUARE + [0.5, 0.5], SQUARE) == pytest.approx(0.25 / 1.75)
    assert iou_2d(SQUARE + [3.0, 0.0], SQUARE) == 0.0
    assert iou_2d(SQUARE[::-1], SQUARE) == pytest.approx(1.0)  # orientation does not matter


def test_l_room_area_and_iou():
    assert abs(geometry.polygon_area(L_ROOM)) == pytest.approx(3.0)
    assert iou_2d(L_ROOM, BIG_SQUARE) == pytest.approx(0.75)
    err_m2, err_pct = area_error(L_ROOM, BIG_SQUARE)
    assert err_m2 == pytest.approx(1.0) and err_pct == pytest.approx(25.0)


def test_iou_3d_boxes_of_different_height():
    assert iou_3d(SQUARE, SQUARE, 2.0, 3.0) == pytest.approx(2.0 / 3.0)
    # half overlap: intersection 0.5 m^2 x 2 m = 1; union 2 + 3 - 1 = 4
    assert iou_3d(SQUARE + [0.5, 0], SQUARE, 2.0, 3.0) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        iou_3d(SQUARE, SQUARE, 0.0, 3.0)


def test_self_intersecting_prediction_is_repaired():
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1]], dtype=float)  # two triangles of 0.25 m^2
    iou, status = polygon_iou(bowtie, SQUARE)
    assert status == "repaired"
    assert iou == pytest.approx(0.5)
    assert iou_2d(bowtie, SQUARE) == pytest.approx(0.5)


def test_unrepairable_prediction_scores_zero_with_reason():
    line = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    assert polygon_iou(line, SQUARE) == (0.0, "unrepairable")
    assert polygon_iou(np.array([[0, 0], [1, np.nan], [0, 1]]), SQUARE) == (0.0, "nonfinite_vertices")
    with pytest.raises(ValueError):
        polygon_iou(SQUARE, line)  # an unusable ground truth is an error, not a score


# ---------------------------------------------------------------------------- per-column metrics
def test_ceiling_height_estimate():
    w, h_cam, h_ceil = 64, 1.6, 2.9
    poly = np.array([[-2, -3], [4, -3], [4, 5], [-2, 5]], dtype=float)
    floor, ceil, _ = geometry.polygon_columns(poly, w, h_cam, h_ceil)
    assert estimate_ceiling_height_m(floor, ceil, h_cam) == pytest.approx(h_ceil)
    assert math.isnan(estimate_ceiling_height_m(floor, -np.abs(ceil), h_cam))


def test_floor_pixel_error_sigma_rmse():
    h = 512
    assert floor_pixel_error(np.array([-0.5]), np.array([-0.5 + np.pi / h]), h)[0] == pytest.approx(1.0)
    mu = np.zeros(4)
    y = np.array([0.05, -0.05, 0.2, -0.3])
    cov, nll, n = sigma_calibration(mu, np.full(4, 0.1), y)
    assert n == 4 and cov == 0.5
    expected = np.mean(np.log(0.1) + y**2 / (2 * 0.01) + 0.5 * np.log(2 * np.pi))
    assert nll == pytest.approx(expected)
    rmse, d1 = depth_rmse_delta1(np.array([1.0, 2.0, 4.0, 3.0]), np.array([1.0, 2.0, 3.0, 3.0]))
    assert rmse == pytest.approx(0.5) and d1 == 0.75


# ---------------------------------------------------------------------------- evaluator
def _room_columns(width=128, h=1.6, ch=2.8):
    poly = np.array([[-2, -3], [4, -3], [4, 5], [-2, 5]], dtype=float)
    floor, ceil, depth = geometry.polygon_columns(poly, width, h, ch)
    return poly, floor, ceil, depth


def test_evaluator_perfect_sample():
    poly, floor, ceil, depth = _room_columns()
    ev = LayoutEvaluator()
    ev.process(floor, depth, 1.6, poly, gt_floor_lat=floor, pred_ceil_lat=ceil, gt_ceiling_height_m=2.8)
    m = ev.evaluate()
    assert set(metric_names()) <= set(m)
    assert m["depth_err_mean"] == pytest.approx(0.0, abs=1e-9)
    assert sum(m[f"depth_count_{k}m"] for k in range(1, 11)) == 128
    assert m["iou2d"] > 0.995 and m["iou3d"] > 0.995  # corners fall between columns (W = 128)
    assert m["floor_px_err"] == pytest.approx(0.0, abs=1e-6)
    assert m["failed"] == {}


def test_evaluator_pools_columns_and_counts_failures():
    poly, floor, ceil, depth = _room_columns(width=64)
    ev = LayoutEvaluator()
    # two samples: one perfect, one 0.5 m too far everywhere except a horizon column (clipped)
    far = geometry.depth_to_floor_lat(depth + 0.5, 1.6)
    far[0] = 0.01  # above the horizon: infinite depth, clipped to MAX_DEPTH_M
    bad_gt = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)  # zero area: unusable
    ev.process(np.stack([floor, far]), np.stack([depth, depth]), np.array([1.6, 1.6]), [poly, bad_gt])
    m = ev.evaluate()
    errs = np.concatenate([np.zeros(64), np.full(63, 0.5), [MAX_DEPTH_M - depth[0]]])
    assert m["depth_err_mean"] == pytest.approx(errs.mean())
    assert m["failed"] == {"gt_polygon_invalid": 1}
    assert m["notes"]["pred_depth_clipped"] == 1
    assert m["n_samples"] == 2
    assert np.isfinite(m["iou2d"])


def test_evaluate_predictions_rows():
    pset = synthetic_prediction_set(n=4, width=128, seed=3)
    rows = evaluate_predictions(pset, MergePolicy())
    assert set(rows) == {"initial", "refine", "merged"}
    assert 0 < rows["merged"]["merged_frac"] < 1
    assert math.isnan(rows["refine"]["sigma_coverage"]) and np.isfinite(rows["initial"]["sigma_coverage"])
    same = evaluate_predictions(pset, MergePolicy(mode="initial"))["merged"]
    for k in ("depth_err_mean", "iou2d", "iou3d", "far_depth_err"):
        assert same[k] == pytest.approx(rows["initial"][k])
    only_init = evaluate_predictions(
        synthetic_prediction_set(n=2, width=64, seed=3, refinement=False), MergePolicy()
    )
    assert set(only_init) == {"initial"}


def test_star_polygon_clips_horizon():
    lat = np.full(16, -0.5)
    lat[3] = 0.2
    poly = star_polygon(lat, 1.6)
    assert np.all(np.isfinite(poly))
    assert np.linalg.norm(poly[3]) == pytest.approx(MAX_DEPTH_M)


# ---------------------------------------------------------------------------- tables and plots
def test_paper_table_and_loader(tmp_path, monkeypatch):
    import json

    from u2rle.tables import load_paper_tables, paper_table

    ours = {f"depth_err_{k}m": 0.01 * k for k in range(1, 11)} | {"iou2d": 0.9139}
    paper = {
        "U2RLE": {
            "bins": [0.034, 0.047, 0.072, 0.127, 0.229, 0.313, 0.437, 0.614, 0.776, 0.942],
            "iou2d": 91.39,
        }
    }
    spread = {"ours": {f"depth_err_{k}m": 0.001 for k in range(1, 11)} | {"iou2d": 0.005}}
    md = paper_table({"ours": ours}, paper, spread).splitlines()
    assert md[0].startswith("| Model | 1 | 2 |") and md[0].endswith("| 2D IoU (%) |")
    assert (
        md[2]
        == "| ours | " + " | ".join(f"{0.01 * k:.3f} ± 0.001" for k in range(1, 11)) + " | 91.39 ± 0.50 |"
    )
    assert md[3].startswith("| U2RLE (paper) | 0.034 |") and md[3].endswith("| 91.39 |")

    monkeypatch.delenv("U2RLE_PAPER_TABLES", raising=False)
    shipped = load_paper_tables()  # the copy inside the package: the paper's published rows
    assert shipped["zind_main"]["U2RLE"] == paper["U2RLE"] and "_about" not in shipped
    assert shipped["zind_main"]["HorizonNet"]["iou2d"] == 89.80
    assert load_paper_tables(tmp_path / "missing.json") is None
    path = tmp_path / "paper_tables.json"
    path.write_text(json.dumps({"_about": "x", "zind_main": paper}))
    monkeypatch.setenv("U2RLE_PAPER_TABLES", str(path))
    assert load_paper_tables() == {"zind_main": paper}


def test_plots_write_files(tmp_path):
    from u2rle.merge import search_policy
    from u2rle.plots import plot_depth_error, plot_policy_heatmap

    pset = synthetic_prediction_set(n=3, width=64, seed=0)
    rows = evaluate_predictions(pset, MergePolicy())
    paper = {"U2RLE": {"bins": [0.1] * 10, "iou2d": 91.0}}
    assert plot_depth_error(rows, tmp_path / "d.png", paper).stat().st_size > 0
    res = search_policy(pset, "depth_err_mean", [0.0, 0.2, 0.5], [0.0, 5.0, 8.0])
    assert plot_policy_heatmap(res, tmp_path / "h.png").stat().st_size > 0
