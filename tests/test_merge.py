"""Uncertainty, merge policies, the exact wedge IoU, and the vectorised policy search."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest
import shapely

from u2rle import geometry
from u2rle.merge import (
    MERGE_MODES,
    MergePolicy,
    PolicyScorer,
    PolicySearchResult,
    search_policy,
    uncertainty_m,
    wedge_intersection_areas,
)
from u2rle.metrics import LayoutEvaluator, clip_depth
from u2rle.predictions import PredictionSet, synthetic_prediction_set

H = 1.6


def _lat(d, h=H):
    return geometry.depth_to_floor_lat(np.asarray(d, dtype=float), h)


def _sigma_for(d, u, h=H):
    """sigma such that Proj(mu + sigma) = d + u for mu = lat(d) (u = inf: past the horizon)."""
    d, u = np.asarray(d, float), np.asarray(u, float)
    far = np.where(np.isfinite(u), _lat(d + np.where(np.isfinite(u), u, 0), h), 0.05)
    return far - _lat(d, h)


# ---------------------------------------------------------------------------- uncertainty
def test_uncertainty_hand_value():
    mu = -math.atan(1.6 / 2.0)  # 2 m away
    sigma = -math.atan(1.6 / 3.0) - mu  # mu + sigma maps to 3 m
    assert uncertainty_m(np.array([mu]), np.array([sigma]), 1.6)[0] == pytest.approx(1.0, abs=1e-12)


def test_uncertainty_horizon_is_inf_never_nan():
    mu = np.array([-0.1, -0.1, -0.1, 0.0, 0.2, -0.3])
    sigma = np.array([0.1, 0.2, 0.05, 0.01, 0.01, np.nan])
    u = uncertainty_m(mu, sigma, 1.6)
    assert np.isinf(u[:2]).all() and np.isfinite(u[2])
    assert np.isinf(u[3:]).all()
    assert not np.isnan(u).any()


def test_uncertainty_batch_shapes():
    d = np.array([[2.0, 4.0, 6.0], [3.0, 5.0, 7.0]])
    h = np.array([1.6, 1.4])
    mu = np.stack([_lat(d[0], 1.6), _lat(d[1], 1.4)])
    sigma = np.stack([_sigma_for(d[0], [0.1, 0.5, 1.0], 1.6), _sigma_for(d[1], [0.2, 0.3, 2.0], 1.4)])
    u = uncertainty_m(mu, sigma, h)
    np.testing.assert_allclose(u, [[0.1, 0.5, 1.0], [0.2, 0.3, 2.0]], atol=1e-9)
    np.testing.assert_allclose(uncertainty_m(mu[1], sigma[1], 1.4), u[1])


# ---------------------------------------------------------------------------- policies
#             U     d_init
_COLUMNS = [
    (0.1, 3.0),
    (0.1, 7.0),
    (0.5, 3.0),
    (0.5, 7.0),
    (np.inf, 3.0),
    (np.inf, 8.0),
    (0.3, 4.9),
    (None, None),
]
_EXPECTED = {
    "u2rle": [3, 5, 7],
    "initial": [],
    "refine": list(range(8)),
    "distance": [1, 3, 5, 7],
    "uncertainty": [2, 3, 4, 5, 6, 7],
}


def _policy_inputs(h=H):
    mu = np.array([_lat(d, h) if d is not None else 0.0 for _, d in _COLUMNS])  # last: at the horizon
    sigma = np.array([_sigma_for(d, u, h) if d is not None else 0.01 for u, d in _COLUMNS])
    ref = mu - 0.01
    return mu, ref, sigma


@pytest.mark.parametrize("mode", MERGE_MODES)
def test_merge_selects_expected_columns(mode):
    mu, ref, sigma = _policy_inputs()
    floor, mask = MergePolicy(0.2, 5.0, mode).apply(mu, ref, sigma, H)
    assert np.flatnonzero(mask).tolist() == _EXPECTED[mode]
    np.testing.assert_array_equal(floor, np.where(mask, ref, mu))
    # batch with per-sample camera heights
    mu2, ref2, sigma2 = _policy_inputs(1.3)
    fb, mb = MergePolicy(0.2, 5.0, mode).apply(
        np.stack([mu, mu2]), np.stack([ref, ref2]), np.stack([sigma, sigma2]), np.array([H, 1.3])
    )
    assert fb.shape == (2, 8)
    assert np.flatnonzero(mb[0]).tolist() == _EXPECTED[mode] == np.flatnonzero(mb[1]).tolist()


def test_policy_validation_and_round_trip():
    p = MergePolicy(0.3, 6.0, "distance")
    assert MergePolicy.from_dict(p.to_dict()) == p
    assert MergePolicy().to_dict() == {"u_threshold": 0.2, "distance_threshold": 5.0, "mode": "u2rle", "heads": "floor",
                                       "refine_weight": 1.0}
    # a policy recorded before blends existed reads as the paper's switch
    assert MergePolicy.from_dict({"u_threshold": 0.2, "distance_threshold": 5.0}).refine_weight == 1.0
    assert MergePolicy.from_dict(MergePolicy(refine_weight=0.4).to_dict()).refine_weight == 0.4
    for bad in (
        {"u_threshold": -0.1},
        {"distance_threshold": -1},
        {"mode": "best"},
        {"u_threshold": math.nan},
        {"refine_weight": 1.5},
        {"refine_weight": -0.1},
        {"refine_weight": math.nan},
        {"refine_weight": 0.5, "heads": "floor+ceil+depth"},  # a blend is of floor boundaries only
    ):
        with pytest.raises(ValueError):
            MergePolicy(**bad)
    with pytest.raises(ValueError):
        MergePolicy.from_dict({"u_threshold": 0.1, "extra": 1})
    with pytest.raises(AttributeError):
        p.mode = "refine"  # frozen
    mu, _, sigma = _policy_inputs()
    assert MergePolicy(mode="initial").apply(mu, None, sigma, H)[1].sum() == 0
    with pytest.raises(ValueError):
        MergePolicy().apply(mu, None, sigma, H)


def test_blended_merge_hand_values():
    # merged columns (d_init 6 m, 7 m, both > 5 m with U = inf) and one kept (d_init 3 m)
    d_init, d_ref = np.array([6.0, 7.0, 3.0]), np.array([8.0, 5.0, 4.0])
    mu, ref = _lat(d_init), _lat(d_ref)
    sigma = _sigma_for(d_init, np.full(3, np.inf))
    for w, want in [(0.25, [6.5, 6.5, 3.0]), (0.5, [7.0, 6.0, 3.0]), (0.0, [6.0, 7.0, 3.0])]:
        floor, mask = MergePolicy(refine_weight=w).apply(mu, ref, sigma, H)
        assert mask.tolist() == [True, True, False]
        np.testing.assert_allclose(geometry.floor_lat_to_depth(floor, H), want, rtol=1e-12)
    # w = 1 is the paper's switch, bit for bit
    floor, _ = MergePolicy(refine_weight=1.0).apply(mu, ref, sigma, H)
    np.testing.assert_array_equal(floor, np.where([True, True, False], ref, mu))
    # a refinement boundary at the horizon counts as 50 m (as the metrics clip it): 0.5 * 50 + 0.5 * 6
    floor, _ = MergePolicy(refine_weight=0.5).apply(mu[:1], np.zeros(1), sigma[:1], H)
    assert geometry.floor_lat_to_depth(floor, H)[0] == pytest.approx(28.0, rel=1e-12)


@pytest.mark.parametrize("objective", ["depth_err_mean", "far_depth_err", "iou2d"])
@pytest.mark.parametrize("w", [0.0, 0.4, 0.75])
def test_blended_search_equals_brute_force(objective, w):
    pset = synthetic_prediction_set(n=5, width=64, seed=7)
    ug, dg = [0.0, 0.1, 0.3, 1.0], [0.0, 3.0, 5.0, 8.0]
    res = search_policy(pset, objective, ug, dg, refine_weight=w)
    assert res.policy.refine_weight == w
    for j, k in itertools.product(range(len(res.u_grid)), range(len(res.d_grid))):
        policy = MergePolicy(float(res.u_grid[j]), float(res.d_grid[k]), refine_weight=w)
        assert res.table[j, k] == pytest.approx(_brute_force(pset, policy, objective), rel=1e-9, abs=1e-12)
    assert res.baselines["refine"] == pytest.approx(
        _brute_force(pset, MergePolicy(mode="refine", refine_weight=w), objective))
    if w == 0.0:  # merging with weight 0 keeps the initial stage's distances everywhere
        assert res.table == pytest.approx(np.full_like(res.table, res.baselines["initial"]), rel=1e-9)


# ---------------------------------------------------------------------------- exact wedge IoU
def _star(depth):
    return depth[:, None] * geometry.lon_to_dir(geometry.column_lons(len(depth)))


@pytest.mark.parametrize(
    "gt",
    [
        np.array([[-2, -3], [4, -3], [4, 5], [-2, 5]], float),  # rectangle around the camera
        np.array(
            [[-1, -1], [6, -1], [6, 1], [1, 1], [1, 5], [-1, 5]], float
        ),  # L: not star-shaped w.r.t. camera
        np.array([[-1, -1], [6, -1], [6, 1], [1, 1], [1, 5], [-1, 5]], float)[::-1],  # clockwise
        np.array([[1, 1], [3, 1], [3, 2], [1, 2]], float),  # camera outside
        shapely.Polygon(
            [(-4, -4), (5, -4), (5, 5), (-4, 5)], holes=[[(1, 1), (1, 2), (2, 2), (2, 1)]]
        ),  # a hole
        shapely.MultiPolygon([shapely.box(-1, -1, 1, 1), shapely.box(2, 2, 4, 3)]),
    ],
)
def test_wedge_intersection_matches_shapely(gt):
    rng = np.random.default_rng(0)
    w = 96
    da, db = rng.uniform(0.5, 7.0, size=(2, 1, w))
    f = wedge_intersection_areas(da, db, [gt], w)
    gt_geom = gt if isinstance(gt, shapely.Geometry) else shapely.Polygon(gt)
    for mask in (np.zeros(w, bool), np.ones(w, bool), rng.random(w) < 0.5):
        d = np.where(mask, db[0], da[0])
        m = mask.astype(int)
        inter = f[0, np.arange(w), m, np.roll(m, -1)].sum()
        expected = shapely.intersection(shapely.Polygon(_star(d)), gt_geom).area
        assert inter == pytest.approx(expected, rel=1e-9, abs=1e-9)


# ---------------------------------------------------------------------------- search vs brute force
def _brute_force(pset, policy, objective):
    floor, _ = policy.apply(
        pset.init_floor_lat, pset.ref_floor_lat, pset.init_sigma_lat, pset.camera_height_m
    )
    ev = LayoutEvaluator()
    ev.process(floor, pset.gt_depth_m, pset.camera_height_m, pset.gt_polygons, valid=pset.valid)
    return ev.evaluate()[objective]


@pytest.mark.parametrize("objective", ["depth_err_mean", "far_depth_err", "iou2d"])
@pytest.mark.parametrize("mode", ["u2rle", "distance", "uncertainty"])
def test_vectorised_search_equals_brute_force(objective, mode):
    pset = synthetic_prediction_set(n=5, width=64, seed=7)
    ug, dg = [0.0, 0.1, 0.3, 1.0], [0.0, 3.0, 5.0, 8.0]
    res = search_policy(pset, objective, ug, dg, mode=mode)
    for j, k in itertools.product(range(len(res.u_grid)), range(len(res.d_grid))):
        policy = MergePolicy(float(res.u_grid[j]), float(res.d_grid[k]), mode)
        assert res.table[j, k] == pytest.approx(_brute_force(pset, policy, objective), rel=1e-9, abs=1e-12)
    assert res.score == (res.table.max() if res.higher_is_better else res.table.min())
    assert res.baselines["paper_default"] == pytest.approx(
        _brute_force(pset, MergePolicy(mode=mode), objective)
    )
    assert res.baselines["initial"] == pytest.approx(
        _brute_force(pset, MergePolicy(mode="initial"), objective)
    )
    assert res.baselines["refine"] == pytest.approx(_brute_force(pset, MergePolicy(mode="refine"), objective))


def test_iou_search_uses_repaired_ground_truth_like_the_evaluator():
    pset = synthetic_prediction_set(n=4, width=64, seed=4)
    pset.gt_polygons[1] = np.array([[-3, -3], [3, 3], [3, -3], [-3, 3]], float)  # bowtie: repaired
    pset.gt_polygons[2] = np.array([[0, 0], [1, 0], [2, 0]], float)  # unusable: left out, counted
    res = search_policy(pset, "iou2d", [0.0, 0.3], [0.0, 6.0])
    for j, k in itertools.product(range(2), range(2)):
        policy = MergePolicy(float(res.u_grid[j]), float(res.d_grid[k]))
        assert res.table[j, k] == pytest.approx(_brute_force(pset, policy, "iou2d"), rel=1e-9)
    assert res.info["n_samples"] == 4 and res.info["n_gt_unusable"] == 1


def test_scorer_off_grid_thresholds():
    pset = synthetic_prediction_set(n=3, width=64, seed=2)
    scorer = PolicyScorer(pset, "depth_err_mean")
    for u, d in [(0.137, 4.21), (0.0, 0.0), (5.0, 1.0)]:
        assert scorer.score(u, d) == pytest.approx(_brute_force(pset, MergePolicy(u, d), "depth_err_mean"))


def _planted_set(seed=0, n=8, w=256):
    """Refinement is better exactly where U > 0.35 m and d_init > 6 m."""
    rng = np.random.default_rng(seed)
    h = np.full(n, H)
    d_init = rng.uniform(1.0, 12.0, size=(n, w))
    u = rng.uniform(0.0, 1.0, size=(n, w))
    mu = _lat(d_init)
    sigma = _sigma_for(d_init, u)
    gt = d_init + 0.1  # the initial stage is 0.1 m off everywhere
    region = (u > 0.35) & (d_init > 6.0)
    ref = _lat(np.where(region, gt + 0.05, gt + 0.3))
    poly = np.array([[-3, -3], [3, -3], [3, 3], [-3, 3]], float)
    return PredictionSet(
        names=[f"p{i}" for i in range(n)],
        width=w,
        camera_height_m=h,
        ceiling_height_m=np.full(n, 2.8),
        gt_floor_lat=_lat(gt),
        gt_ceil_lat=np.full((n, w), 0.3),
        gt_depth_m=gt,
        valid=np.ones((n, w), bool),
        gt_polygons=[poly] * n,
        init_floor_lat=mu,
        init_sigma_lat=sigma,
        ref_floor_lat=ref,
    )


@pytest.mark.parametrize("objective", ["depth_err_mean", "far_depth_err"])
def test_search_finds_planted_optimum(objective):
    pset = _planted_set()
    res = search_policy(
        pset, objective, u_grid=np.round(np.arange(0, 1.0001, 0.05), 4), d_grid=np.arange(0, 12.01, 0.5)
    )
    assert res.policy == MergePolicy(0.35, 6.0, "u2rle")
    assert res.score < res.baselines["initial"] and res.score < res.baselines["refine"]
    assert res.score == pytest.approx(_brute_force(pset, res.policy, objective))


def test_result_round_trip(tmp_path):
    pset = synthetic_prediction_set(n=3, width=64, seed=1)
    res = search_policy(pset, "iou2d", [0.0, 0.2, 0.5], [0.0, 5.0])
    assert res.table.shape == (3, 2) and res.higher_is_better
    back = PolicySearchResult.load(res.save(tmp_path / "r.json"))
    assert back.policy == res.policy and back.objective == "iou2d"
    np.testing.assert_allclose(back.table, res.table)
    np.testing.assert_allclose(back.u_grid, res.u_grid)
    with pytest.raises(ValueError):
        search_policy(pset, "nope")
    with pytest.raises(ValueError):
        search_policy(pset, "depth_err_mean", u_grid=[-1.0])


def test_search_needs_refinement():
    with pytest.raises(ValueError, match="refinement"):
        search_policy(synthetic_prediction_set(n=2, width=32, refinement=False))


def test_clip_depth_matches_metrics():
    assert clip_depth(np.array([np.inf]))[0] == 50.0


# ---------------------------------------------------------------------------- optuna and import hygiene
def test_optuna_search_is_deterministic():
    from pipelines.merge_search import optuna_search_policy

    pset = synthetic_prediction_set(n=4, width=64, seed=5)
    a = optuna_search_policy(pset, "depth_err_mean", n_trials=6, seed=3)
    b = optuna_search_policy(pset, "depth_err_mean", n_trials=6, seed=3)
    assert a.trials == b.trials and a.policy == b.policy and len(a.trials) == 6
    scorer = PolicyScorer(pset, "depth_err_mean")
    u, d, s = a.trials[0]
    assert s == pytest.approx(scorer.score(u, d))
    assert a.score == min(t[2] for t in a.trials)


def test_library_imports_no_orchestration():
    code = (
        "import sys, u2rle.merge, u2rle.metrics, u2rle.predictions, u2rle.plots, u2rle.tables; "
        "bad = [m for m in ('ray', 'optuna', 'mlflow', 'matplotlib') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
