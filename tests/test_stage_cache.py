"""The stage cache: trials that share a stage train it once; concurrent trials wait;
a killed training resumes; the Ray-free trial and its MLflow logging."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from pipelines.stage_cache import StageCache, stage_key
from pipelines.trial import InjectedFailure, MergeSection, TrialConfig, run_trial
from u2rle.merge import DEFAULT_D_GRID, DEFAULT_U_GRID
from u2rle.predictions import PredictionSet

from .conftest import tiny_train_config

DATA = "synthetic:n=6,seed=7,val_size=3,test_size=3"
SHARED = {
    "data": DATA,
    "width": 128,
    "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
    "optim": {"epochs": 1, "batch_size": 3},
    "workers": 0,
}


def _trial(**merge):
    return TrialConfig(shared=SHARED, merge=MergeSection(**merge), overlays=1)


def test_trials_differing_only_in_merge_thresholds_train_each_stage_once(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    a = run_trial(_trial(u_threshold=0.1, distance_threshold=2.0), tmp_path / "a", cache)
    assert a.trained == {"initial": True, "refine": True}
    import u2rle.inference as inf

    def no_forward(*args, **kw):
        raise AssertionError("the second trial ran a forward pass")

    monkeypatch.setattr(inf, "run_stage", no_forward)
    b = run_trial(_trial(u_threshold=0.4, distance_threshold=6.0), tmp_path / "b", cache)
    assert b.trained == {"initial": False, "refine": False}
    assert a.stages == b.stages
    assert len(list((cache / "stages").glob("*/DONE"))) == 2
    assert b.metrics["merge/u_threshold"] == 0.4 and b.metrics["merge/distance_threshold"] == 6.0
    # both trials scored the same cached predictions, with their own policies
    assert a.rows["initial"] == b.rows["initial"]
    for name in ("metrics.json", "table.md", "depth_error.png", "policy_heatmap.png", "overlay_0.png"):
        assert (tmp_path / "b" / name).is_file(), name
    assert {"val/depth_err_1m", "val/iou2d", "val_initial/iou2d", "val_refine/far_depth_err",
            "objective"} <= set(b.metrics)


def _brute_force_depth_err(pset: PredictionSet, u_grid: np.ndarray, d_grid: np.ndarray) -> np.ndarray:
    """Merged mean depth error for every grid cell, straight from the paper's rule.

    Written from the definitions (not through u2rle.merge): per column, depth
    ``d = h / tan(-lat)`` (``inf`` at or above the horizon), ``U = |d(mu + sigma) - d(mu)|``;
    the refinement's floor boundary is taken where ``U > u`` and ``d(mu) > d``; the
    error is ``|clip(d_merged, 1e-3, 50) - d_gt|`` (``inf`` -> 50 m) pooled over columns
    with a finite, non-negative ground truth.
    """
    h = pset.camera_height_m[:, None]

    def raw_depth(lat: np.ndarray) -> np.ndarray:
        return np.where(lat < 0, h / np.tan(np.where(lat < 0, -lat, 1.0)), np.inf)

    d_init, d_ref = raw_depth(pset.init_floor_lat), raw_depth(pset.ref_floor_lat)
    d_far = raw_depth(pset.init_floor_lat + pset.init_sigma_lat)
    both = np.isfinite(d_init) & np.isfinite(d_far)
    unc = np.where(both, np.abs(np.where(both, d_far, 0.0) - np.where(both, d_init, 0.0)), np.inf)
    gt = pset.gt_depth_m
    ok = np.isfinite(gt) & (gt >= 0) & pset.valid

    def err(d: np.ndarray) -> np.ndarray:
        return np.abs(np.where(np.isfinite(d), np.clip(d, 1e-3, 50.0), 50.0) - np.where(ok, gt, 0.0))

    e_init, e_ref = err(d_init)[ok], err(d_ref)[ok]
    unc, d_init = unc[ok], d_init[ok]
    table = np.empty((len(u_grid), len(d_grid)))
    for i, u in enumerate(u_grid):
        for j, d in enumerate(d_grid):
            take = (unc > u) & (d_init > d)
            table[i, j] = np.where(take, e_ref, e_init).sum() / ok.sum()
    return table


def test_searched_policy_when_thresholds_are_not_fixed(tmp_path):
    res = run_trial(_trial(), tmp_path / "t", tmp_path / "cache")
    searched = json.loads((tmp_path / "t" / "policy_search.json").read_text())
    assert res.policy.u_threshold == searched["policy"]["u_threshold"]
    # The default objective (mean depth error, lower is better) over the default grid,
    # recomputed by brute force on the trial's own cached validation predictions: the
    # trial reports the grid's minimum, at the policy it chose.
    # the trial caches the initial stage alone (for the refinement's selection) and both stages
    (pset,) = [p for p in map(PredictionSet.load, (tmp_path / "cache" / "predictions").glob("predictions-*.npz"))
               if p.has_refinement]
    table = _brute_force_depth_err(pset, DEFAULT_U_GRID, DEFAULT_D_GRID)
    assert res.metrics["objective"] == pytest.approx(table.min(), rel=1e-9)
    i = int(np.flatnonzero(DEFAULT_U_GRID == res.policy.u_threshold)[0])
    j = int(np.flatnonzero(DEFAULT_D_GRID == res.policy.distance_threshold)[0])
    assert table[i, j] == pytest.approx(table.min(), rel=1e-9)
    assert table.max() > table.min()  # the grid does matter on these predictions


def test_injected_failure_raises(tmp_path):
    cfg = TrialConfig(shared=SHARED, inject_failure="refine", overlays=0)
    with pytest.raises(InjectedFailure, match="refine"):
        run_trial(cfg, tmp_path / "t", tmp_path / "cache")


def _train_in_process(cache_root: str, q) -> None:
    cfg = tiny_train_config(DATA, width=128)
    q.put(StageCache(cache_root).get_or_train(cfg).trained_here)


def test_concurrent_trials_wait_for_one_training(tmp_path):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_train_in_process, args=(str(tmp_path), q)) for _ in range(2)]
    for p in procs:
        p.start()
    results = sorted(q.get(timeout=240) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    assert results == [False, True]  # exactly one trained, the other waited and loaded it


KILLABLE = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {root!r})
    from tests.conftest import tiny_train_config
    from pipelines.stage_cache import StageCache

    def report(record, ckpt):
        if record["epoch"] == 1:
            Path({marker!r}).write_text("epoch 1 saved")
            time.sleep(120)  # the test kills us here

    cfg = tiny_train_config({data!r}, width=128, epochs=2)
    StageCache({cache!r}).get_or_train(cfg, report=report)
""")


def test_killed_training_resumes_from_its_last_checkpoint(tmp_path):
    root = str(Path(__file__).resolve().parent.parent)
    marker = tmp_path / "marker"
    code = KILLABLE.format(root=root, marker=str(marker), data=DATA, cache=str(tmp_path / "cache"))
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, "the training process died early"
            assert time.monotonic() < deadline
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    cfg = tiny_train_config(DATA, width=128, epochs=2)
    key, _ = stage_key(cfg)
    entry = tmp_path / "cache" / "stages" / key
    assert (entry / "last.pt").is_file() and not (entry / "DONE").exists()
    before = json.loads((entry / "metrics.json").read_text())["epochs"]
    assert len(before) == 1
    seen = []
    res = StageCache(tmp_path / "cache").get_or_train(cfg, report=lambda rec, ck: seen.append(rec["epoch"]))
    assert res.trained_here and seen == [2]  # only the missing epoch was trained
    assert json.dumps(res.history[0], sort_keys=True) == json.dumps(before[0], sort_keys=True)
    assert (entry / "DONE").is_file() and not (entry / "last.pt").exists()


def test_local_trial_logs_to_mlflow(tmp_path):
    from mlflow.tracking import MlflowClient

    from pipelines.local import run_local_trial

    space = tmp_path / "tiny.yaml"
    space.write_text(json.dumps({"trial": {"shared": SHARED, "overlays": 1},
                                 "space": {"merge.u_threshold": {"choice": [0.1, 0.3]}}}))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    res = run_local_trial(space, tracking_uri=uri, storage=tmp_path / "runs")
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("tiny")
    (run,) = client.search_runs([exp.experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["u2rle.role"] == "trial"
    assert run.data.metrics["objective"] == pytest.approx(res.metrics["objective"])
    assert run.data.params["sampled.merge.u_threshold"] == "0.1"
    assert {"val/depth_err_mean", "val/iou2d", "val_initial/iou2d", "merge/u_threshold"} <= set(run.data.metrics)
    assert {a.path for a in client.list_artifacts(run.info.run_id)} >= {"metrics.json", "policy_heatmap.png"}
    with pytest.raises(InjectedFailure):
        run_local_trial(space, overrides=["inject_failure=initial"], tracking_uri=uri, storage=tmp_path / "runs")
    failed = [r for r in client.search_runs([exp.experiment_id]) if r.info.status == "FAILED"]
    assert len(failed) == 1 and "InjectedFailure" in failed[0].data.tags["u2rle.error"]
