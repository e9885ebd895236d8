"""Selection in the sweep on real Ray Tune + MLflow, with stub trials of known objectives:
the best trial is the argmin / argmax of its objective, ASHA stops exactly the trials its
rule names on the merged objective against the refinement epoch, and a contradicting
``search.mode`` is refused at load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from pipelines.space import load_space
from pipelines.stub_trial import stub_objective
from u2rle.config import ConfigError

pytestmark = pytest.mark.slow

STUB = "pipelines.stub_trial:stub_trial"
NUS = [3.0, 1.0, 4.0, 2.0, 5.0, 0.5]


def _space(tmp_path, name, objective="depth_err_mean", refine_epochs=1, scheduler=None, mode=None, nus=NUS):
    search = {"searcher": "grid", "num_samples": 1, "max_concurrent": 1}
    if scheduler:
        search["scheduler"] = scheduler
    if mode:
        search["mode"] = mode
    doc = {"trial": {"shared": {"data": "synthetic:n=6,seed=0,val_size=3,test_size=3", "width": 128,
                                "optim": {"epochs": 1}},
                     "refine": {"optim": {"epochs": refine_epochs}}, "merge": {"objective": objective}},
           "space": {"refine.loss.nu": {"grid": list(nus)}}, "search": search, "resources": {"cpu": 1}}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _children(uri, experiment):
    from mlflow.tracking import MlflowClient

    c = MlflowClient(uri)
    exp = c.get_experiment_by_name(experiment)
    runs = c.search_runs([exp.experiment_id], max_results=1000)
    return c, [r for r in runs if r.data.tags.get("u2rle.role") == "trial"], \
        next(r for r in runs if r.data.tags.get("u2rle.role") == "sweep")


# the max direction (iou2d) in the default suite, the min direction in the long suite
@pytest.mark.parametrize("objective", [pytest.param("depth_err_mean", marks=pytest.mark.long), "iou2d"])
def test_best_trial_is_the_argmin_or_argmax_of_its_objective(tmp_path, objective):
    from pipelines.sweep import run_sweep

    space = _space(tmp_path, f"best-{objective}", objective=objective)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    res = run_sweep(space, tracking_uri=uri, storage=tmp_path / "sweeps", num_cpus=2, trial_fn=STUB)
    c, children, parent = _children(uri, f"best-{objective}")
    assert len(children) == len(NUS)
    finals = {r.data.tags["u2rle.trial_id"]: r.data.metrics[f"val/{objective}"] for r in children}
    # independent of the code under test: the stub's closed form, the objective's direction by hand
    want_nu = max(NUS) if objective == "iou2d" else min(NUS)
    best_run = next(r for r in children if math.isclose(r.data.metrics[f"val/{objective}"],
                                                        stub_objective(want_nu, 1)))
    assert res.best_trial_id == best_run.data.tags["u2rle.trial_id"]
    assert parent.data.tags["u2rle.best_trial_id"] == res.best_trial_id
    assert parent.data.tags["u2rle.best_trial_run_id"] == best_run.info.run_id
    assert parent.data.params["search.mode"] == ("max" if objective == "iou2d" else "min")
    assert sorted(finals.values()) == sorted(stub_objective(n, 1) for n in NUS)


def _asha_expected(values: list[list[float]], grace: int, rf: float, max_t: int, mode: str) -> list[int]:
    """Trials (in arrival order, one at a time) that ASHA's rule stops, and at which epoch.

    The rule (Li et al., ASHA): rungs at grace * rf**k up to max_t; a trial reaching a rung
    it has no value at is compared with the values recorded there so far and stops when
    it is worse than their (1 - 1/rf) quantile (in the objective's direction).
    """
    n_rungs = int(np.log(max_t / grace) / np.log(rf) + 1)
    rungs = sorted((grace * rf**k for k in range(n_rungs)), reverse=True)
    recorded: dict[float, list[float]] = {m: [] for m in rungs}
    stopped_at = []
    for curve in values:
        mine: set[float] = set()
        stop = 0
        for epoch, v in enumerate(curve, start=1):
            reward = -v if mode == "min" else v
            for m in rungs:  # highest rung first
                if epoch >= m and m in mine:
                    break  # decided at this rung already
                if epoch < m:
                    continue
                if recorded[m] and reward < np.percentile(recorded[m], (1 - 1 / rf) * 100):
                    stop = epoch
                recorded[m].append(reward)
                mine.add(m)
                break
            if stop:
                break
        stopped_at.append(stop)
    return stopped_at


def test_asha_stops_exactly_the_trials_its_rule_names(tmp_path):
    from pipelines.sweep import run_sweep

    epochs, grace, rf, max_t = 4, 1, 2, 4
    space = _space(tmp_path, "asha", refine_epochs=epochs,
                   scheduler={"type": "asha", "grace_period": grace, "reduction_factor": rf, "max_t": max_t})
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    res = run_sweep(space, tracking_uri=uri, storage=tmp_path / "sweeps", num_cpus=2, trial_fn=STUB)
    c, children, _ = _children(uri, "asha")
    by_nu = {float(r.data.params["sampled.refine.loss.nu"]): r for r in children}
    assert sorted(by_nu) == sorted(NUS)
    curves = [[stub_objective(nu, e) for e in range(1, epochs + 1)] for nu in NUS]
    expected = _asha_expected(curves, grace, rf, max_t, "min")
    assert any(expected) and not all(expected)  # the case exercises both outcomes
    for nu, stop in zip(NUS, expected, strict=True):
        run = by_nu[nu]
        history = c.get_metric_history(run.info.run_id, "objective")
        steps = sorted(m.step for m in history)
        if stop:
            assert run.data.tags.get("u2rle.stopped_early") == "true", (nu, stop)
            assert steps == list(range(1, stop + 1)), (nu, steps)  # logged per refinement epoch until stopped
            assert "val/depth_err_mean" not in run.data.metrics
        else:
            assert "u2rle.stopped_early" not in run.data.tags, nu
            per_epoch = {m.step: m.value for m in history}
            assert set(range(1, epochs + 1)) <= set(per_epoch)
            assert math.isclose(per_epoch[1], stub_objective(nu, 1))
        assert run.info.status == "FINISHED"
    survivors = [nu for nu, stop in zip(NUS, expected, strict=True) if not stop]
    best = next(r for r in children if r.data.tags["u2rle.trial_id"] == res.best_trial_id)
    assert float(best.data.params["sampled.refine.loss.nu"]) == min(survivors)


def test_hand_computed_asha_case():
    # the simulator above on a case worked by hand: rf 2, rungs at 1 and 2 (max_t 2);
    # trial 0 (values 4, 3.5) records; trial 1 (2, 1.5) is better; trial 2 (5, ...) is worse
    # than the median of {-4, -2} = -3 at rung 1 -> stopped at epoch 1; trial 3 (3, 2.5) is
    # better than the median of {-4, -2, -5} = -4 at rung 1, and at rung 2 worse than the
    # median of {-3.5, -1.5} = -2.5 (-2.5 < -2.5 is false) -> continues
    curves = [[4, 3.5], [2, 1.5], [5, 4.5], [3, 2.5]]
    assert _asha_expected(curves, 1, 2, 2, "min") == [0, 0, 1, 0]


def test_contradicting_mode_is_refused_at_load(tmp_path):
    space = _space(tmp_path, "bad", objective="iou2d", mode="min")
    with pytest.raises(ConfigError, match=r"bad\.yaml: search\.mode: 'min' contradicts merge\.objective 'iou2d'"):
        load_space(space)
    ok = load_space(_space(tmp_path, "ok", objective="iou2d"))
    assert ok.mode() == "max"
    minimal = load_space(_space(tmp_path, "m", mode="min"))
    with pytest.raises(ConfigError, match=r"\+ overrides: search\.mode: 'min' contradicts"):
        minimal.mode(["merge.objective=iou2d"])


def test_objective_cannot_be_searched(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"space": {"merge.objective": {"choice": ["iou2d", "depth_err_mean"]}}}))
    with pytest.raises(ConfigError, match=r"s\.yaml: space\.merge\.objective: cannot be searched"):
        load_space(p)
