"""Pipeline cases: sweep overhead through Ray Tune + MLflow, and the stage cache's saving
on the ablation grid (one process per case; ``run_all.py`` runs them).

    python benchmarks/bench_sweep.py overhead [--trials 4] [--repeats 3] [--marginal 12]
    python benchmarks/bench_sweep.py cache_saving [--seeds 0,1]
    python benchmarks/bench_sweep.py registration [--repeats 3]

Overhead per trial = (sweep wall time - the trials' own time) / K, with trials run one at a
time so their own times add up; the trials are tiny (128x256, ResNet-18, 3 panoramas, one
epoch) and share their stages through the cache after the first.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml
from common import emit, record

TINY = {
    "data": "synthetic:n=3,seed=0,val_size=2,test_size=2",
    "width": 128,
    "model": {"backbone": "resnet18", "compression": "cphc", "rnn_hidden": 32, "rnn_layers": 1},
    "optim": {"epochs": 1, "batch_size": 3},
    "workers": 0,
}


def _profiled(tmp: str) -> tuple[dict, Any]:
    """Wrap the driver's MLflow calls, Ray start/stop and the Tune run in timers."""
    import ray

    import pipelines.sweep as sweep
    from pipelines.progress import Timings
    from pipelines.tracking import Tracker

    timings = Timings()
    saved: dict = {}

    def wrap(owner, attr: str, label: str) -> None:
        fn = getattr(owner, attr)
        saved[(owner, attr)] = fn

        def timed_call(*a, **k):
            with timings(label):
                return fn(*a, **k)

        setattr(owner, attr, timed_call)

    for attr in ("__init__", "start_run", "end_run", "log_params", "log_metrics", "set_tags", "log_artifacts"):
        wrap(Tracker, attr, f"driver: mlflow {attr.strip('_')}")
    import pipelines.model_registry as registry

    wrap(registry, "register_sweep_best", "driver: register the champion model")
    wrap(registry, "log_trial_model", "driver: register: log the model (pyfunc)")
    wrap(sweep, "_init_ray", "driver: ray.init")
    wrap(ray, "shutdown", "driver: ray.shutdown")
    from ray.tune import Tuner

    wrap(Tuner, "fit", "driver: Tuner.fit (trials + scheduling + state syncs)")
    return saved, timings


def _trial_profile(trial_dirs: list[Path]) -> dict[str, Any]:
    """From each trial's timing.json: actor start and imports before the trial function,
    the trial's own time, the gaps between consecutive trials (one at a time)."""
    rows = []
    for d in trial_dirs:
        f = d / "timing.json"
        if f.is_file():
            t = json.loads(f.read_text())
            t["own_s"] = json.loads((d / "result.json").read_text())["metrics"]["time/trial_s"]
            rows.append(t)
    rows.sort(key=lambda t: t["function_entered"])
    prof: dict[str, Any] = {"trials": len(rows), "new_processes": sum(1 for t in rows if t["trial_in_process"] == 1)}
    starts = [t["function_entered"] - t["process_start"] for t in rows
              if t.get("process_start") and t["trial_in_process"] == 1]
    prof["process_start_to_trial_function_s"] = starts
    prof["trial_module_import_s"] = [round(t["trial_import_s"], 3) for t in rows]
    # time between one trial's run_trial end and the next trial's function entry (driver
    # bookkeeping, MLflow callbacks, state syncs, actor start or reuse)
    prof["gap_between_trials_s"] = [round(b["function_entered"] - a["run_trial_end"], 3)
                                    for a, b in zip(rows, rows[1:], strict=False)]
    prof["outside_own_time_in_trial_function_s"] = [
        round(t["run_trial_end"] - t["function_entered"] - t["own_s"], 3) for t in rows]
    return prof


def _one_sweep(k: int) -> tuple[float, list[float], dict[str, Any]]:
    """One sweep of ``k`` tiny trials, one at a time: wall seconds, each trial's own seconds, profile."""
    from pipelines.sweep import run_sweep

    with tempfile.TemporaryDirectory(prefix="u2rle-bench-") as tmp:
        space = Path(tmp) / "overhead.yaml"
        space.write_text(yaml.safe_dump({
            "trial": {"shared": TINY, "overlays": 0},
            "space": {"merge.u_threshold": {"grid": [round(0.05 * (i + 1), 3) for i in range(k)]}},
            "search": {"searcher": "grid", "num_samples": 1, "max_concurrent": 1},
            "resources": {"cpu": 1}}))
        saved, timings = _profiled(tmp)
        try:
            t0 = time.perf_counter()
            res = run_sweep(space, tracking_uri=f"sqlite:///{tmp}/mlflow.db", storage=Path(tmp) / "sweeps",
                            num_cpus=2, evaluate_test=False)
            wall = time.perf_counter() - t0
        finally:
            for (owner, attr), fn in saved.items():
                setattr(owner, attr, fn)
        trial_dirs = sorted((Path(tmp) / "sweeps" / res.name / "trials").iterdir())
        own = [json.loads((d / "result.json").read_text())["metrics"]["time/trial_s"] for d in trial_dirs
               if (d / "result.json").is_file()]
        return wall, own, {"driver": timings.as_dict(), **_trial_profile(trial_dirs)}


def case_overhead(args) -> list[dict]:
    """Overhead per trial of a K-trial sweep, and (with ``--marginal K2``) its split into a
    fixed cost per sweep and a marginal cost per trial from a second, longer sweep run
    right after: ``marginal = (overhead(K2) - overhead(K)) / (K2 - K)``."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from pipelines.tracking import prepare_sqlite_store

    # A machine's first sqlite store builds the cached empty schema (MLflow's migrations,
    # ~3 s) once; later stores are copies. Build it outside the timed sweeps (recorded).
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-") as tmp:
        t0 = time.perf_counter()
        prepare_sqlite_store(f"sqlite:///{tmp}/warm.db")
        store_s = time.perf_counter() - t0
    # the K-trial sweep ``--repeats`` times, one after another: its median overhead is the
    # record (Ray's start and the first trial process vary by ~1 s from run to run here)
    runs = [_one_sweep(args.trials) for _ in range(args.repeats)]
    overheads = [w - sum(o) for w, o, _ in runs]
    wall, own, profile = runs[sorted(range(len(runs)), key=overheads.__getitem__)[len(runs) // 2]]
    k = len(own)
    cfg = {"trials": k, "concurrency": 1, "tracking": "sqlite (driver-side MLflow)", "searcher": "grid",
           "repeats": len(runs), "overhead_s_per_trial_each_run": [round(v / k, 3) for v in overheads],
           "value_is": "the median run's (wall - trials' own time) / trials",
           "includes": "ray.init/shutdown, Tune scheduling, trial processes, MLflow parent+child runs, artifacts, "
                       "registering the best trial's model",
           "sweep_wall_s": wall, "trials_own_s": sum(own),
           "store_before_timing_s": store_s,
           "store_note": "the first new store on a machine also builds the cached empty MLflow schema "
                         "(once, ~3 s); store_before_timing_s is that step in this run"}
    recs = [record("sweep_overhead_s_per_trial", (wall - sum(own)) / k, "s", cfg, profile=profile),
            record("sweep_wall_s", wall, "s", cfg)]
    if args.marginal:
        wall2, own2, profile2 = _one_sweep(args.marginal)
        k2 = len(own2)
        over1, over2 = wall - sum(own), wall2 - sum(own2)
        marginal = (over2 - over1) / (k2 - k)
        cfg2 = {**cfg, "trials": [k, k2], "sweep_wall_s": [wall, wall2], "trials_own_s": [sum(own), sum(own2)],
                "overhead_s": [over1, over2]}
        recs += [record("sweep_overhead_marginal_s_per_trial", marginal, "s", cfg2, profile=profile2,
                        note=f"(overhead of {k2} trials - overhead of {k}) / {k2 - k}"),
                 record("sweep_overhead_fixed_s", over1 - k * marginal, "s", cfg2,
                        note="per sweep: Ray start/stop, MLflow store, first trial process, model registration")]
    return recs


def case_cache_saving(args) -> list[dict]:
    from pipelines.ablation import run_ablation

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    seeds = [int(s) for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-") as tmp:
        space = Path(tmp) / "ablation-tiny.yaml"
        src = yaml.safe_load((Path(__file__).resolve().parent.parent / "search_spaces" / "ablation.yaml").read_text())
        src["trial"] = {"shared": TINY, "overlays": 0}
        src["ablation"]["seeds"] = seeds
        space.write_text(yaml.safe_dump(src))
        t0 = time.perf_counter()
        res = run_ablation(space, tracking_uri=f"sqlite:///{tmp}/mlflow.db", storage=Path(tmp) / "sweeps",
                           num_cpus=2)
        wall = time.perf_counter() - t0
    slots = 2 * res.trials
    cfg = {"variants": ["base", "hcm", "l1", "plain"], "seeds": seeds, "trials": res.trials, "stage_slots": slots,
           "stage_trainings": res.stage_trainings, "wall_s": wall}
    return [record("ablation_stage_trainings", res.stage_trainings, "trainings", cfg),
            record("ablation_stage_cache_saving", 1 - res.stage_trainings / slots, "fraction", cfg)]


def case_registration(args) -> list[dict]:
    """Registering a trial's model against a real MLflow HTTP tracking server (the cluster
    setup): a one-trial tiny sweep supplies the trial folder and its MLflow run (params and
    every metric's history); each repeat copies that run into a fresh run on the server and
    times :func:`pipelines.model_registry.log_trial_model` (package, log, serving-input check,
    register, alias) into it. Imports are warmed first (:func:`prewarm`), as in a sweep."""
    import mlflow
    from mlflow.entities import Metric, Param

    from pipelines.mlflow_server import MlflowServer
    from pipelines.model_registry import log_trial_model, prewarm
    from pipelines.sweep import run_sweep

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-") as tmp:
        space = Path(tmp) / "one.yaml"
        space.write_text(yaml.safe_dump({"trial": {"shared": TINY, "overlays": 0},
                                         "space": {"merge.u_threshold": {"grid": [0.1]}},
                                         "search": {"searcher": "grid", "num_samples": 1, "max_concurrent": 1},
                                         "resources": {"cpu": 1}}))
        local = f"sqlite:///{tmp}/mlflow.db"
        res = run_sweep(space, tracking_uri=local, storage=Path(tmp) / "sweeps", num_cpus=2, evaluate_test=False,
                        register_model=False)
        src = mlflow.MlflowClient(local)
        [trial_run] = src.search_runs([src.get_experiment_by_name(res.experiment).experiment_id],
                                      f"tags.`u2rle.trial_id` = '{res.best_trial_id}'")
        history = [m for k in trial_run.data.metrics for m in src.get_metric_history(trial_run.info.run_id, k)]
        params = [Param(k, v) for k, v in trial_run.data.params.items()]
        trial_dir = Path(tmp) / "sweeps" / res.name / "trials" / res.best_trial_id
        prewarm()
        times = []
        with MlflowServer(f"sqlite:///{tmp}/server.db", Path(tmp) / "artifacts") as server:
            client = mlflow.MlflowClient(server.url)
            experiment_id = client.create_experiment("registration")
            for _ in range(args.repeats):
                run_id = client.create_run(experiment_id).info.run_id
                for i in range(0, len(history), 1000):  # MLflow's batch limit
                    client.log_batch(run_id, metrics=[Metric(m.key, m.value, m.timestamp, m.step)
                                                      for m in history[i:i + 1000]],
                                     params=params if i == 0 else [])
                t0 = time.perf_counter()
                log_trial_model(trial_dir, server.url, run_id, "u2rle-bench", "champion")
                times.append(time.perf_counter() - t0)
    cfg = {"tracking": "MLflow HTTP server on 127.0.0.1 (sqlite backend, artifacts served)",
           "metric_keys": len(trial_run.data.metrics), "metric_points": len(history), "params": len(params),
           "repeats": len(times), "runs_s": [round(t, 3) for t in times], "value_is": "median",
           "model": "tiny trial (128x256, ResNet-18, CPHC)"}
    return [record("register_model_http_s", sorted(times)[len(times) // 2], "s", cfg)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", choices=["overhead", "cache_saving", "registration"])
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3, help="K-trial sweeps to run; the median is recorded")
    ap.add_argument("--marginal", type=int, default=0,
                    help="also run a sweep of this many trials (fixed vs marginal cost)")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    cases = {"overhead": case_overhead, "cache_saving": case_cache_saving, "registration": case_registration}
    emit(cases[args.case](args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
