"""Every choice made on the objective it names, in its direction, on validation only:
the conditional threshold search against brute force, checkpoint selection, the
refinement stage chosen on its merge, evaluate's validation-only search, and a trial
whose choices do not move when the test split's labels are poisoned."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from u2rle.merge import MergePolicy, search_policy
from u2rle.metrics import evaluate_predictions
from u2rle.objectives import OBJECTIVES, get_objective, merge_objectives
from u2rle.predictions import synthetic_prediction_set

U_GRID = [0.0, 0.1, 0.3, 0.8]
D_GRID = [0.0, 2.0, 4.0, 7.0]


@pytest.fixture(scope="module")
def pset():
    return synthetic_prediction_set(n=10, width=64, seed=3)


def _brute(pset, objective, us, ds):
    """Every policy scored by the evaluator (an independent path from the vectorised scorer)."""
    return np.array([[evaluate_predictions(pset, MergePolicy(u, d))["merged"][objective] for d in ds] for u in us])


def test_registry_directions_are_the_papers():
    assert get_objective("iou2d").mode == "max" and get_objective("depth_err_mean").mode == "min"
    assert get_objective("far_depth_err").is_better(0.5, 0.7) and get_objective("iou2d").is_better(0.7, 0.5)
    assert not get_objective("iou2d").is_better(math.nan, 0.1)
    assert get_objective("iou2d").best_index([0.2, math.nan, 0.9, 0.9]) == 2
    assert get_objective("depth_err_mean").best_index([0.2, math.nan, 0.1, 0.1]) == 2
    assert set(merge_objectives()) == {"depth_err_mean", "far_depth_err", "iou2d"} <= set(OBJECTIVES)
    with pytest.raises(ValueError, match=r"select_metric: unknown objective 'depth_err_man'"):
        get_objective("depth_err_man", "select_metric")


@pytest.mark.parametrize("objective", ["depth_err_mean", "far_depth_err", "iou2d"])
@pytest.mark.parametrize("fixed_u,fixed_d", [(None, None), (0.3, None), (None, 4.0), (0.25, None), (0.3, 7.0)])
def test_conditional_search_equals_brute_force(pset, objective, fixed_u, fixed_d):
    res = search_policy(pset, objective, U_GRID, D_GRID, fixed_u=fixed_u, fixed_d=fixed_d)
    d = res.merge_search_dict()
    us = sorted(set(U_GRID) | ({fixed_u} if fixed_u is not None else set()))  # a fixed value joins the grid
    assert d["u_grid"] == us and d["d_grid"] == D_GRID
    brute = _brute(pset, objective, us, D_GRID)
    np.testing.assert_allclose(np.array(d["scores"], dtype=float), brute, rtol=1e-9, atol=1e-12)
    allowed = [(i, j) for i, u in enumerate(us) for j, dd in enumerate(D_GRID)
               if (fixed_u is None or u == fixed_u) and (fixed_d is None or dd == fixed_d)]
    pick = max if OBJECTIVES[objective].higher_is_better else min
    best = pick(brute[i, j] for i, j in allowed)
    assert math.isclose(d["chosen"]["score"], best, rel_tol=1e-9)
    i, j = us.index(d["chosen"]["u_threshold"]), D_GRID.index(d["chosen"]["distance_threshold"])
    assert (i, j) in allowed and math.isclose(brute[i, j], best, rel_tol=1e-9)
    assert d["fixed"] == {"u_threshold": fixed_u, "distance_threshold": fixed_d}
    assert d["higher_is_better"] is OBJECTIVES[objective].higher_is_better and d["objective"] == objective


def test_one_fixed_threshold_is_not_replaced_by_the_joint_optimum(pset):
    joint = search_policy(pset, "depth_err_mean", U_GRID, D_GRID)
    other_u = next(u for u in U_GRID if u != joint.policy.u_threshold)
    given = search_policy(pset, "depth_err_mean", U_GRID, D_GRID, fixed_u=other_u)
    row = _brute(pset, "depth_err_mean", [other_u], D_GRID)[0]
    assert given.policy.u_threshold == other_u
    assert given.policy.distance_threshold == D_GRID[int(np.argmin(row))]


def test_merge_heads_floor_keeps_the_initial_ceiling_and_depth(pset):
    floor = evaluate_predictions(pset, MergePolicy(0.0, 0.0, heads="floor"))["merged"]
    full = evaluate_predictions(pset, MergePolicy(0.0, 0.0, heads="floor+ceil+depth"))["merged"]
    init = evaluate_predictions(pset, MergePolicy(mode="initial"))["initial"]
    assert floor["depth_err_mean"] == full["depth_err_mean"]  # the floor boundary is merged either way
    assert floor["depth_head_err_mean"] == init["depth_head_err_mean"] != full["depth_head_err_mean"]


def test_selector_scores_the_merge_of_refinement_outputs(pset):
    from u2rle.selection import MergedSelector

    initial = dataclasses.replace(pset, ref_floor_lat=None, ref_ceil_lat=None, ref_depth_m=None)
    sel = MergedSelector(initial, "iou2d", u_grid=U_GRID, d_grid=D_GRID, fixed_d=4.0, initial_key="k")
    out = sel({"floor": pset.ref_floor_lat, "ceil": pset.ref_ceil_lat, "depth": pset.ref_depth_m})
    want = search_policy(pset, "iou2d", U_GRID, D_GRID, fixed_d=4.0)
    assert out["score"] == pytest.approx(want.score) and out["distance_threshold"] == 4.0
    assert sel.describe()["initial_key"] == "k" and sel.describe()["fixed"]["distance_threshold"] == 4.0
    with pytest.raises(ValueError, match="same validation split"):
        sel({"floor": pset.ref_floor_lat[:3], "ceil": pset.ref_ceil_lat[:3], "depth": pset.ref_depth_m[:3]})


class _ScriptedSelector:
    """Returns preset scores per epoch (a selector whose best epoch is known)."""

    def __init__(self, scores, objective="iou2d"):
        self.scores, self.calls, self.objective = list(scores), 0, get_objective(objective)

    def describe(self):
        return {"on": "scripted", "scores": self.scores}

    def __call__(self, outputs):
        assert outputs["floor"].ndim == 2
        self.calls += 1
        return {"score": self.scores[self.calls - 1], "u_threshold": 0.0, "distance_threshold": 0.0}


@pytest.mark.parametrize("objective,scores,best",
                         [("iou2d", [0.3, 0.9, 0.5], 2), ("depth_err_mean", [0.3, 0.9, 0.1], 3)])
def test_best_checkpoint_follows_the_selector_in_its_direction(tmp_path, tiny_config, objective, scores, best):
    from u2rle.train import train

    cfg = tiny_config(stage="refine", epochs=3, width=128)
    sel = _ScriptedSelector(scores, objective)
    res = train(cfg, tmp_path / "run", progress=False, selector=sel)
    assert sel.calls == 3 and res.best_epoch == best
    meta = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert meta["select_metric"] == f"merged/{objective}" and meta["selection"]["on"] == "scripted"
    assert meta["selection"]["higher_is_better"] is OBJECTIVES[objective].higher_is_better
    assert [e["select/score"] for e in meta["epochs"]] == scores


def test_select_metric_direction_and_refusal(tmp_path, tiny_config):
    from u2rle.train import TrainConfig, train

    assert TrainConfig(stage="refine").select_metric == "far_depth_err"  # the walls it is for
    assert TrainConfig(stage="initial").select_metric == "depth_err_mean"
    with pytest.raises(ValueError, match=r"select_metric: unknown objective 'iou_2d'"):
        TrainConfig(select_metric="iou_2d")
    res = train(tiny_config(epochs=3, width=128, select_metric="iou2d", lr=3e-3), tmp_path / "r", progress=False)
    ious = [e["val/iou2d"] for e in res.history]
    assert res.best_epoch == int(np.nanargmax(ious)) + 1  # maximised, not minimised


# --------------------------------------------------------------------------------------
# A real trial: choices are made on validation and never move with the test labels
# --------------------------------------------------------------------------------------
TRIAL = {"shared": {"data": "synthetic:n=6,seed=5,val_size=3,test_size=3", "width": 128,
                    "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
                    "optim": {"epochs": 2, "batch_size": 3, "lr": 0.002}, "workers": 0},
         "merge": {"objective": "iou2d", "u_threshold": 0.1, "u_grid": [0.0, 0.1, 0.5], "d_grid": [0.0, 2.0, 4.0]},
         "overlays": 0, "test": True}


def _poison_test_split(monkeypatch) -> list[str]:
    """Test-split samples get other rooms' layouts (labels poisoned) wherever they are opened:
    at the data layer (:func:`u2rle.data.open_dataset`, under every ``open_spec`` of training,
    validation, the merge search and evaluation alike); other splits unchanged. Returns the
    list of specs opened with ``split=test``, filled as they are opened."""
    import u2rle.data as data

    real = data.open_dataset
    opened: list[str] = []

    def poisoned(name, root=None, **options):
        samples = real(name, root, **options)
        if options.get("split") != "test":
            return samples
        opened.append(f"{name}:{options}")
        other = real(name, root, **{**options, "seed": int(options.get("seed", 0)) + 94})
        return [dataclasses.replace(s, polygon_m=o.polygon_m * 1.7, occluders_m=o.occluders_m)
                for s, o in zip(samples, other, strict=True)]

    monkeypatch.setattr(data, "open_dataset", poisoned)
    return opened


def test_trial_choices_never_read_test(tmp_path, monkeypatch):
    from pipelines.trial import TrialConfig, run_trial
    from u2rle.config import from_dict

    cfg = from_dict(TrialConfig, json.loads(json.dumps(TRIAL)), "trial")
    clean = run_trial(cfg, tmp_path / "clean", cache_root=tmp_path / "cache-clean")
    opened = _poison_test_split(monkeypatch)
    dirty = run_trial(cfg, tmp_path / "dirty", cache_root=tmp_path / "cache-dirty")
    assert opened  # the test split was opened (by the final evaluation only: choices did not move)
    assert clean.policy == dirty.policy and clean.policy.u_threshold == 0.1  # the fixed one is kept
    for stage in ("initial", "refine"):
        a = json.loads((tmp_path / "cache-clean" / "stages" / clean.stage_keys[stage] / "metrics.json").read_text())
        b = json.loads((tmp_path / "cache-dirty" / "stages" / dirty.stage_keys[stage] / "metrics.json").read_text())
        assert a["best"] == b["best"]
    assert clean.stage_keys == dirty.stage_keys
    assert {k: v for k, v in clean.metrics.items() if k.startswith("val")} == \
        {k: v for k, v in dirty.metrics.items() if k.startswith("val")}
    assert clean.metrics["test/iou2d"] != dirty.metrics["test/iou2d"]  # the poison did reach test
    # the refinement stage was chosen on the merged validation objective with this initial stage
    meta = json.loads((tmp_path / "cache-clean" / "stages" / clean.stage_keys["refine"] / "metrics.json").read_text())
    assert meta["select_metric"] == "merged/iou2d" and meta["selection"]["initial_key"] == clean.stage_keys["initial"]
    scores = [e["select/score"] for e in meta["epochs"]]
    assert meta["best"]["epoch"] == int(np.nanargmax(scores)) + 1
    record = json.loads((tmp_path / "clean" / "merge_search.json").read_text())
    assert record["fixed"] == {"u_threshold": 0.1, "distance_threshold": None}
    row = record["scores"][record["u_grid"].index(0.1)]  # the only row the fixed threshold allows
    assert record["chosen"]["score"] == pytest.approx(max(row))
    assert record["chosen"]["distance_threshold"] == record["d_grid"][int(np.argmax(row))]
    assert clean.metrics["objective"] == pytest.approx(clean.metrics["val/iou2d"])


def test_evaluate_searches_on_val_and_refuses_to_tune_on_what_it_reports(tmp_path, tiny_config, capsys):
    from u2rle.cli import main
    from u2rle.evaluate import cached_predictions
    from u2rle.train import train

    data = "synthetic:n=8,seed=3,val_size=3,test_size=3"
    ckpts = [train(tiny_config(tmp_data=data, stage=s, width=128), tmp_path / s, progress=False).best_checkpoint
             for s in ("initial", "refine")]
    args = ["evaluate", "--initial", str(ckpts[0]), "--refine", str(ckpts[1]), "--data", data,
            "--search", "iou2d", "--out"]
    assert main([*args, str(tmp_path / "test"), "--split", "test"]) == 0
    meta = json.loads((tmp_path / "test" / "metrics.json").read_text())
    assert meta["policy"]["searched_on"] == "val" and meta["split"] == "test"
    vset = cached_predictions(ckpts[0], ckpts[1], data, "val", tmp_path / "independent")
    want = search_policy(vset, "iou2d")  # the search on val, computed here on its own
    assert (meta["policy"]["u_threshold"], meta["policy"]["distance_threshold"]) == \
        (want.policy.u_threshold, want.policy.distance_threshold)
    for split in ("val", "all"):
        assert main([*args, str(tmp_path / split), "--split", split]) == 2
        assert "would tune on the split it reports" in capsys.readouterr().err
        assert not (tmp_path / split / "metrics.json").exists()
