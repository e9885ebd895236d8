"""The safe selection: a merge policy that wins on far walls by losing a near depth bin is
refused (hand-built predictions, against a brute force over the threshold grid through
the evaluator), its fallback to the paper's policy or to merging nothing, the same value
in the trial's rows, and a checkpoint metric undefined on validation (no wall beyond 5 m)
refused before training or replaced by the configured fallback, as recorded."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from u2rle import geometry
from u2rle.merge import MergePolicy, search_policy
from u2rle.metrics import depth_bin_labels, evaluate_predictions
from u2rle.objectives import NEAR_SAFE, OBJECTIVES, add_constrained_values, get_objective, policy_objectives
from u2rle.predictions import synthetic_prediction_set
from u2rle.selection import SelectionUndefined, resolve_selection, search_merge_policy

from .conftest import tiny_train_config

U_GRID = [0.0, 0.1, 0.3]
D_GRID = [0.0, 2.0, 4.0, 7.0]
SAFE = "far_depth_err_safe"


@pytest.fixture(scope="module")
def trap():
    """Predictions where merging more wins far walls and loses the 3-4 m bin.

    Bin 4 (3-4 m): the initial stage is nearly exact and estimates < 4 m, the refinement
    stage is 1 m too far. Far walls (>= 5 m): the refinement stage is exact; the initial
    stage puts every other far column at 3 m (merged only below a 3 m distance gate, with
    the bin-4 columns) and the rest 0.5 m too far. Other columns: both stages agree.
    """
    p = synthetic_prediction_set(n=8, width=64, seed=5)
    h = p.camera_height_m[:, None]
    gt = p.gt_depth_m
    lab = depth_bin_labels(gt)
    near4, far = lab == 4, gt >= 5.0
    alt = (np.arange(p.width)[None, :] % 2 == 0) & far
    d_init = geometry.floor_lat_to_depth(p.init_floor_lat, h)
    d_init = np.where(near4, gt - 0.05, np.where(alt, 3.0, np.where(far, gt + 0.5, d_init)))
    d_ref = np.where(near4, gt + 1.0, np.where(far, gt, d_init))
    init = geometry.depth_to_floor_lat(d_init, h)
    pset = dataclasses.replace(p, init_floor_lat=init, ref_floor_lat=geometry.depth_to_floor_lat(d_ref, h),
                               init_sigma_lat=np.full_like(init, 0.05))
    assert near4.sum() > 20 and alt.sum() > 20 and (far & ~alt).sum() > 20
    return pset


def _close(a, b) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def _brute(pset, us, ds):
    """(far error, feasible) per cell, every policy through the evaluator; feasibility by hand."""
    far, ok = np.zeros((len(us), len(ds))), np.zeros((len(us), len(ds)), dtype=bool)
    for i, u in enumerate(us):
        for j, d in enumerate(ds):
            rows = evaluate_predictions(pset, MergePolicy(u, d))
            far[i, j] = rows["merged"]["far_depth_err"]
            ok[i, j] = all(not (rows["merged"][f"depth_err_{k}m"] > 1.01 * rows["initial"][f"depth_err_{k}m"])
                           for k in (1, 2, 3, 4))
    return far, ok


def test_registry_lists_the_safe_objective_for_merges_only():
    o = get_objective(SAFE)
    assert o.mode == "min" and o.base == "far_depth_err" and o.constraint is NEAR_SAFE
    assert SAFE in policy_objectives() and NEAR_SAFE.rel_tol == 0.01 and NEAR_SAFE.bins == (1, 2, 3, 4)
    assert "0-4 m" in o.rule() and "merging nothing" in o.rule()
    from u2rle.train import TrainConfig

    with pytest.raises(ValueError, match="select_metric: unknown objective 'far_depth_err_safe'"):
        TrainConfig(stage="refine", select_metric=SAFE)  # needs the initial stage: merges only
    with pytest.raises(ValueError, match="PolicyScorer|merge search"):
        search_policy(synthetic_prediction_set(n=2, width=64), SAFE)  # the plain scorer refuses it


def test_the_far_winner_loses_a_near_bin_and_is_refused(trap):
    plain = search_policy(trap, "far_depth_err", U_GRID, D_GRID)
    safe = search_merge_policy(trap, SAFE, U_GRID, D_GRID)
    far, ok = _brute(trap, U_GRID, D_GRID)
    # the unconstrained far-wall optimum is a gate below 3 m: it merges the 3-4 m walls
    i, j = U_GRID.index(plain.policy.u_threshold), D_GRID.index(plain.policy.distance_threshold)
    assert _close(plain.score, far.min()) and not ok[i, j]
    rows = evaluate_predictions(trap, plain.policy)
    assert rows["merged"]["depth_err_4m"] > 1.5 * rows["initial"]["depth_err_4m"]
    # the constrained choice is the brute force's best feasible cell
    want = np.where(ok, far, np.inf)
    i, j = U_GRID.index(safe.policy.u_threshold), D_GRID.index(safe.policy.distance_threshold)
    assert ok[i, j] and _close(safe.score, want.min())
    assert safe.score > plain.score and safe.policy.distance_threshold == 4.0 and safe.info["fallback"] is None
    np.testing.assert_array_equal(safe.info["feasible"], ok)
    np.testing.assert_allclose(safe.table, np.where(ok, far, np.nan), rtol=1e-9, atol=1e-9)
    # the evaluator-row value agrees: the far error where feasible, +inf where not
    o = OBJECTIVES[SAFE]
    merged = add_constrained_values(evaluate_predictions(trap, safe.policy))
    assert _close(merged["merged"][SAFE], safe.score)
    assert o.value(rows["merged"], rows["initial"]) == math.inf


@pytest.mark.parametrize("fixed_u,fixed_d", [(0.0, 0.0), (0.1, 2.0), (None, 2.0), (0.1, 4.0)])
def test_fixed_thresholds_fall_back_only_when_infeasible(trap, fixed_u, fixed_d):
    res = search_merge_policy(trap, SAFE, U_GRID, D_GRID, fixed_u=fixed_u, fixed_d=fixed_d)
    far, ok = _brute(trap, U_GRID, D_GRID)
    allowed = np.array([[(fixed_u is None or u == fixed_u) and (fixed_d is None or d == fixed_d) for d in D_GRID]
                        for u in U_GRID])
    if (allowed & ok).any():
        assert res.info["fallback"] is None and _close(res.score, far[allowed & ok].min())
        return
    # no allowed cell is feasible: the better feasible one of the paper's 0.2 m / 5 m and merging nothing
    cands = {"paper": MergePolicy(0.2, 5.0), "merge nothing": MergePolicy(mode="initial")}
    scored = {}
    for name, pol in cands.items():
        r = add_constrained_values(evaluate_predictions(trap, pol))
        scored[name] = r["merged"][SAFE]
    assert scored["merge nothing"] == evaluate_predictions(trap, MergePolicy(mode="initial"))["initial"][
        "far_depth_err"]
    best = min(scored, key=scored.get)
    assert res.info["fallback"] == best and _close(res.score, scored[best])
    assert math.isfinite(res.score)


@pytest.mark.parametrize("weights", [(0.0, 0.5, 1.0), (0.3, 0.7)])
def test_blend_weight_search_is_the_best_feasible_policy_over_every_weight(trap, weights):
    res = search_merge_policy(trap, SAFE, U_GRID, D_GRID, refine_weights=weights)
    best = (math.inf, None)
    for w in weights:
        for u in U_GRID:
            for d in D_GRID:
                rows = add_constrained_values(evaluate_predictions(trap, MergePolicy(u, d, refine_weight=w)))
                v = rows["merged"][SAFE]  # +inf where a near bin loses more than 1 %
                if v < best[0] - 1e-12:
                    best = (v, w)
    assert math.isfinite(best[0]) and _close(res.score, best[0]) and res.policy.refine_weight == best[1]
    assert sorted(float(k) for k in res.info["weights"]) == sorted(weights)
    rows = add_constrained_values(evaluate_predictions(trap, res.policy))
    assert _close(rows["merged"][SAFE], res.score)


def test_blend_cancels_opposite_misses():
    """Far walls: the initial stage 1 m short, the refinement 1 m long; a half blend is exact
    there, and the search over weights finds it (near walls: both stages agree)."""
    p = synthetic_prediction_set(n=6, width=64, seed=3)
    h = p.camera_height_m[:, None]
    gt = p.gt_depth_m
    far = gt >= 5.0
    assert far.sum() > 30
    d_init = np.where(far, gt - 1.0, gt * 1.02)
    d_ref = np.where(far, gt + 1.0, gt * 1.02)
    pset = dataclasses.replace(p, init_floor_lat=geometry.depth_to_floor_lat(d_init, h),
                               ref_floor_lat=geometry.depth_to_floor_lat(d_ref, h),
                               init_sigma_lat=np.full_like(p.init_floor_lat, 0.05))
    switch = search_merge_policy(pset, SAFE, U_GRID, D_GRID)
    blend = search_merge_policy(pset, SAFE, U_GRID, D_GRID, refine_weights=[0.0, 0.25, 0.5, 0.75, 1.0])
    assert switch.policy.refine_weight == 1.0 and switch.score == pytest.approx(1.0, rel=1e-9)
    assert blend.policy.refine_weight == 0.5 and blend.score == pytest.approx(0.0, abs=1e-9)
    assert blend.info["weights"]["0.25"]["score"] == pytest.approx(0.5, rel=1e-9)


def test_a_trial_searches_the_blend_weight_when_it_is_not_fixed():
    from pipelines.trial import MergeSection, choose_policy

    pset = synthetic_prediction_set(n=6, width=64, seed=3)
    policy, search, record = choose_policy(pset, MergeSection(objective=SAFE, refine_weight=None, u_grid=U_GRID,
                                                              d_grid=D_GRID, w_grid=(0.0, 0.5, 1.0)))
    want = search_merge_policy(pset, SAFE, U_GRID, D_GRID, refine_weights=[0.0, 0.5, 1.0])
    assert policy == want.policy and _close(record["chosen"]["score"], want.score)
    assert record["chosen"]["refine_weight"] == policy.refine_weight and set(record["refine_weights"]) == {
        "0", "0.5", "1"}
    fixed, _, record = choose_policy(pset, MergeSection(objective=SAFE, u_grid=U_GRID, d_grid=D_GRID))
    assert fixed.refine_weight == 1.0 and "refine_weights" not in record  # the default: the paper's switch
    for bad in ({"refine_weight": 1.2}, {"refine_weight": None, "w_grid": (0.5, -0.1)},
                {"refine_weight": 0.5, "heads": "floor+ceil+depth"}):
        with pytest.raises(ValueError, match="merge.refine_weight"):
            MergeSection(**bad)


def test_merge_search_on_a_set_without_far_walls_is_refused():
    p = synthetic_prediction_set(n=3, width=64, seed=0)
    near = dataclasses.replace(p, valid=p.valid & (p.gt_depth_m < 5.0))
    with pytest.raises(SelectionUndefined, match="no column with ground truth >= 5 m"):
        search_merge_policy(near, SAFE)


class _Room:
    def __init__(self, depth: float) -> None:
        self.depth = depth

    def columns(self, width: int):
        return np.zeros(width), np.zeros(width), np.full(width, self.depth)


def test_resolve_selection_refuses_or_names_the_fallback():
    far = get_objective("far_depth_err")
    assert resolve_selection(far, [_Room(3.0), _Room(6.0)], 64, None) is None
    assert resolve_selection(get_objective("depth_err_mean"), [_Room(3.0)], 64, None) is None
    assert resolve_selection(far, [], 64, None) is None  # no validation: the last epoch, as documented
    with pytest.raises(SelectionUndefined, match="far_depth_err is undefined.*select_fallback"):
        resolve_selection(far, [_Room(3.0)], 64, None)
    fb = resolve_selection(far, [_Room(3.0)], 64, "depth_err_mean")
    assert fb["metric"] == "depth_err_mean" and fb["requested"] == "far_depth_err" and "5 m" in fb["fallback_reason"]
    with pytest.raises(SelectionUndefined, match="undefined too"):
        resolve_selection(get_objective(SAFE), [_Room(3.0)], 64, "far_depth_err")


# synthetic seed 5: both validation rooms have no wall beyond 3.4 m
NEAR_VAL = "synthetic:n=4,seed=5,val_size=2,split=val"


def test_refinement_without_far_validation_is_refused_before_training(tmp_path, monkeypatch):
    import u2rle.train as train_mod

    def no_training(*a, **k):  # training must not start
        raise AssertionError("training started")

    monkeypatch.setattr(train_mod, "LayoutTargets", no_training)
    cfg = tiny_train_config("synthetic:n=4,seed=5,val_size=2", stage="refine", width=128, val_data=NEAR_VAL)
    assert cfg.select_metric == "far_depth_err" and cfg.select_fallback is None
    with pytest.raises(SelectionUndefined, match="far_depth_err is undefined"):
        train_mod.train(cfg, tmp_path, progress=False)
    assert not (tmp_path / "best.pt").exists()


def test_refinement_without_far_validation_falls_back_as_named(tmp_path):
    from u2rle.train import train

    cfg = tiny_train_config("synthetic:n=4,seed=5,val_size=2", stage="refine", width=128, val_data=NEAR_VAL,
                            select_fallback="depth_err_mean", epochs=2)
    res = train(cfg, tmp_path, progress=False)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    sel = metrics["selection"]
    assert metrics["select_metric"] == sel["metric"] == "depth_err_mean" and sel["requested"] == "far_depth_err"
    assert "no wall" not in sel["metric"] and ">= 5 m" in sel["fallback_reason"]
    scores = [e["val/depth_err_mean"] for e in metrics["epochs"]]
    assert res.best_epoch == 1 + int(np.argmin(scores)) and _close(res.best_score, min(scores))
    assert all(math.isnan(e["val/far_depth_err"]) for e in metrics["epochs"] if "val/far_depth_err" in e)


@pytest.mark.parametrize("name", ["farwall", "farwall_real"])
def test_farwall_spaces_select_safely(name):
    from pathlib import Path

    from pipelines.space import load_space

    space = load_space(Path(__file__).resolve().parent.parent / "search_spaces" / f"{name}.yaml")
    assert space.objective().name == SAFE and space.mode() == "min"  # the searcher, ASHA and best trial
    cfg = space.trial_config()
    ref = cfg.stage_config("refine")
    assert cfg.merge.select_refine == "merged" and ref.select_fallback == "depth_err_mean"
    if name == "farwall_real":  # real appearance from the ZInD sample's training rooms only, the pretrained encoder
        assert (ref.model.backbone, ref.model.pretrained) == ("efficientnet-lite0", "imagenet")
        for spec in (ref.data, cfg.stage_config("initial").data, cfg.shared["val_data"], cfg.test_data):
            assert "appearance=zind:" in spec and "appearance_split=train" in spec and "holdout=zind:" in spec
            assert "clutter=home" in spec and "camera=real" in spec
        assert cfg.merge.refine_weight is None and cfg.merge.refine_weights[0] == 0.0  # the blend is searched


SAFE_TRIAL = {"shared": {"data": "synthetic:n=6,seed=5,profile=far,val_size=3,test_size=3", "width": 128,
                         "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
                         "optim": {"epochs": 2, "batch_size": 3, "lr": 0.002}, "workers": 0},
              "merge": {"objective": SAFE, "u_grid": [0.0, 0.2, 0.5], "d_grid": [0.0, 3.0, 5.0]},
              "refine": {"select_fallback": "depth_err_mean"}, "overlays": 0}


def test_a_trial_selects_its_merge_and_checkpoint_safely(tmp_path):
    from pipelines.trial import TrialConfig, run_trial
    from u2rle.config import from_dict
    from u2rle.evaluate import cached_predictions

    cfg = from_dict(TrialConfig, json.loads(json.dumps(SAFE_TRIAL)), "trial")
    res = run_trial(cfg, tmp_path / "t", cache_root=tmp_path / "cache")
    m = res.metrics
    assert math.isfinite(m["objective"]) and m["objective"] == m[f"val/{SAFE}"]
    assert m["val_paper/far_depth_err"] == m["val_paper/far_depth_err"]  # the paper's row is always there
    # the chosen policy is feasible on validation, by the brute-force rule on the evaluator's rows
    pset = cached_predictions(res.stages["initial"], res.stages["refine"], SAFE_TRIAL["shared"]["data"], "val",
                              tmp_path / "cache" / "predictions", width=128)
    rows = evaluate_predictions(pset, res.policy)
    assert all(not (rows["merged"][f"depth_err_{k}m"] > 1.01 * rows["initial"][f"depth_err_{k}m"])
               for k in (1, 2, 3, 4))
    assert _close(rows["merged"]["far_depth_err"], m["objective"])
    result = json.loads((tmp_path / "t" / "result.json").read_text())
    sel = result["selection"]
    assert "0-4 m" in sel["merge"] and sel["stages"]["refine"]["metric"] == f"merged/{SAFE}"
    assert m["select/refine_fallback"] == 0.0 and m["merge/fallback"] == float(sel["merge_fallback"] is not None)
    record = json.loads((tmp_path / "t" / "merge_search.json").read_text())
    assert record["objective"] == SAFE and "0-4 m" in record["rule"]
    meta = json.loads((tmp_path / "cache" / "stages" / res.stage_keys["refine"] / "metrics.json").read_text())
    scores = [e["select/score"] for e in meta["epochs"]]  # the ASHA fidelity: the safe merged objective
    assert all(math.isfinite(s) for s in scores) and meta["best"]["epoch"] == int(np.argmin(scores)) + 1


def test_baselines_under_the_safe_objective(trap):
    res = search_merge_policy(trap, SAFE, U_GRID, D_GRID)
    for name, pol in (("initial", MergePolicy(mode="initial")), ("refine", MergePolicy(mode="refine")),
                      ("paper_default", MergePolicy(0.2, 5.0))):
        want = add_constrained_values(evaluate_predictions(trap, pol))["merged"][SAFE]
        assert res.baselines[name] == want or _close(res.baselines[name], want), name
    assert res.baselines["refine"] == math.inf  # always merging loses the 3-4 m bin
