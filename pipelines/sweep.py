"""The distributed sweep: Ray Tune trials, an Optuna (TPE) searcher, MLflow from the driver.

    u2rle sweep --space search_spaces/debug.yaml                      # local, sqlite tracking
    u2rle sweep --space search_spaces/paper.yaml --address auto \\
        --storage /shared/u2rle --tracking-uri http://tracking:5000  # an existing Ray cluster
    u2rle sweep --space search_spaces/debug.yaml --resume debug-20261214-101500

Each trial is :func:`pipelines.trial.run_trial` (both stages, merge search, validation
metrics); this module only wraps it for Tune, reports its metrics (the one place that
calls ``tune.report``), attaches MLflow on the driver, picks the best trial on the
validation objective and evaluates that trial once on the test split. Stages are cached
content-addressed under ``<storage>/<name>/cache`` so trials that share a stage train it
once, and merge thresholds in the space are scored on cached predictions.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ray.tune import Callback

from pipelines.space import SearchSpace, describe, load_space
from pipelines.tracking import Tracker, default_tracking_uri, flatten_params, is_remote_uri
from u2rle.objectives import Objective

__all__ = ["SweepResult", "ClusterUnreachable", "run_sweep", "check_cluster_reach", "tune_trial", "choose_best"]

log = logging.getLogger(__name__)

RAY_BOOKKEEPING = {"time_this_iter_s", "time_total_s", "timestamp", "training_iteration", "pid", "hostname",
                   "node_ip", "done", "time_since_restore", "iterations_since_restore", "checkpoint_dir_name",
                   "date", "trial_id", "experiment_tag", "should_checkpoint", "config"}


STATE_SYNC_PERIOD_S = 5


class ClusterUnreachable(ValueError):
    """The storage path or the tracking store cannot be reached from every node."""


@dataclass
class SweepResult:
    name: str
    storage: Path
    experiment: str
    parent_run_id: str
    best_trial_id: str | None
    best_metrics: dict[str, Any]
    best_policy: dict[str, Any] | None
    test_metrics: dict[str, Any]
    n_trials: int
    n_errored: int
    stage_trainings: int
    wall_s: float
    model_uri: str | None = None  # models:/NAME/VERSION of the best trial (alias champion)


# --------------------------------------------------------------------------------------
# The Tune side (runs in trial processes)
# --------------------------------------------------------------------------------------
def _report_to_tune(metrics: dict[str, Any], checkpoint_dir: Path | None) -> None:
    """The single place u2rle reports to Ray Tune (its reporting API has moved before)."""
    import ray
    from ray import tune

    out = {k: v for k, v in metrics.items()}
    out["u2rle_node_id"] = ray.get_runtime_context().get_node_id()
    with tempfile.TemporaryDirectory(prefix="u2rle-ckpt-") as tmp:
        # a small checkpoint: where the trial's state lives (the stage cache holds the weights)
        state = {"checkpoint_dir": str(checkpoint_dir) if checkpoint_dir else None, "time": time.time(),
                 "objective": metrics.get("objective")}
        Path(tmp, "trial_state.json").write_text(json.dumps(state))
        tune.report(out, checkpoint=tune.Checkpoint.from_directory(tmp))


def resolve_trial_config(base: dict[str, Any], params: dict[str, Any]):
    """The trial config of sampled ``params``: the space's fixed settings, the sweep's
    overrides, an ablation variant's overrides (``_variant``) and seed (``_seed``)."""
    space = load_space(base["space_path"])
    extra = list(base.get("overrides", []))
    variant = params.get("_variant")
    if variant is not None:
        extra += [f"{k}={json.dumps(v)}" for k, v in base["variants"][variant].items()]
    if params.get("_seed") is not None:
        extra.append(f"shared.seed={int(params['_seed'])}")
    return space.trial_config({k: v for k, v in params.items() if not k.startswith("_")}, extra)


def tune_trial(params: dict[str, Any], base: dict[str, Any]) -> None:
    """Tune function trainable: sampled ``params`` (dotted keys) + the sweep's fixed ``base``."""
    from ray import tune

    if base.get("log_level"):
        logging.basicConfig(level=base["log_level"])
    cfg = resolve_trial_config(base, params)
    trial_id = tune.get_context().get_trial_id()
    workdir = Path(base["sweep_dir"]) / "trials" / trial_id
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "params.json").write_text(json.dumps(params, indent=2, default=str))
    if tune.get_checkpoint() is not None:
        log.info("trial %s restarts; finished stages come from the cache, a killed one resumes", trial_id)
    run = _trial_function(base.get("trial_fn"))
    run(cfg, workdir, cache_root=Path(base["sweep_dir"]) / "cache", report=_report_to_tune)


def _trial_function(path: str | None):
    """``pipelines.trial.run_trial``, or another function with its signature named as
    ``"module:function"`` (a sweep's ``trial_fn``: e.g. stub trials with known objectives)."""
    if not path:
        from pipelines.trial import run_trial

        return run_trial
    import importlib

    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


# --------------------------------------------------------------------------------------
# MLflow on the driver
# --------------------------------------------------------------------------------------
class MlflowDriverCallback(Callback):
    """Child runs per trial, created and ended by the driver (FINISHED or FAILED).

    Picklable (Tune stores callbacks with the experiment state): the live client is
    dropped and re-created, and runs are found again by their tags after a restore.
    """

    def __init__(self, tracking_uri: str, experiment: str, parent_id: str, base: dict[str, Any],
                 extra_tags: dict[str, str] | None = None) -> None:
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.parent_id = parent_id
        self.base = dict(base)
        self.sweep_dir = Path(base["sweep_dir"])
        self.extra_tags = dict(extra_tags or {})
        self._runs: dict[str, str] = {}
        self._refine_epochs: dict[str, int] = {}
        self._tracker: Tracker | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_tracker"] = None
        return state

    @property
    def tracker(self) -> Tracker:
        if self._tracker is None:
            self._tracker = Tracker(self.tracking_uri, self.experiment)
        return self._tracker

    def _run_for(self, trial) -> str:
        run_id = self._runs.get(trial.trial_id)
        if run_id is None:
            tags = {"u2rle.role": "trial", "u2rle.trial_id": trial.trial_id, **self.extra_tags}
            params = {k: v for k, v in trial.config.items() if not k.startswith("_")}
            tags.update({f"u2rle.{k[1:]}": str(v) for k, v in trial.config.items() if k.startswith("_")})
            run_id = self.tracker.start_run(trial.trial_id, tags, parent_id=self.parent_id,
                                            reuse_tags={"u2rle.trial_id": trial.trial_id,
                                                        "mlflow.parentRunId": self.parent_id})
            self._runs[trial.trial_id] = run_id
            try:
                cfg = resolve_trial_config(self.base, dict(trial.config))
                self.tracker.log_params(run_id, flatten_params(cfg.resolved()))
            except Exception as exc:  # noqa: BLE001 - a bad config fails the trial, not the logging
                self.tracker.set_tags(run_id, {"u2rle.config_error": str(exc)})
            self.tracker.log_params(run_id, {f"sampled.{k}": v for k, v in params.items()})
        return run_id

    def on_trial_start(self, iteration, trials, trial, **info):
        self._run_for(trial)

    def on_trial_result(self, iteration, trials, trial, result, **info):
        metrics = {k: v for k, v in result.items() if k not in RAY_BOOKKEEPING}
        run_id = self._run_for(trial)
        # ``objective`` is logged against its fidelity, the refinement epoch (the final
        # value, of the chosen checkpoint and policy, at the last one), so the MLflow curve
        # shows what the scheduler saw; everything else against Tune's iteration
        objective = metrics.pop("objective", None)
        self.tracker.log_metrics(run_id, metrics, step=int(result.get("training_iteration", 0)))
        if "refine/epoch" in metrics:
            self._refine_epochs[trial.trial_id] = int(metrics["refine/epoch"])
        if objective is not None and (self._refine_epochs.get(trial.trial_id) is not None):
            self.tracker.log_metrics(run_id, {"objective": objective}, step=self._refine_epochs[trial.trial_id])

    def _finish(self, trial, status: str, error: str | None = None) -> None:
        run_id = self._run_for(trial)
        work = self.sweep_dir / "trials" / trial.trial_id
        tags = {"u2rle.status": status.lower()}
        last = trial.last_result or {}
        if "u2rle_node_id" in last:
            tags["u2rle.node_id"] = last["u2rle_node_id"]
        if error:
            tags["u2rle.error"] = error[-4000:]
        if status == "FINISHED" and not (work / "result.json").is_file():
            tags["u2rle.stopped_early"] = "true"  # e.g. by ASHA: the trial ended before its merge
        try:
            self.tracker.set_tags(run_id, tags)
            files = [work / n for n in ("metrics.json", "table.md", "depth_error.png", "merge_search.json",
                                        "policy_search.json", "policy_heatmap.png", "trial.json", "result.json")]
            self.tracker.log_artifacts(run_id, files + sorted(work.glob("overlay_*.png")))
        except Exception as exc:  # noqa: BLE001 - artifacts must not keep a run RUNNING
            log.warning("trial %s: could not log artifacts: %s", trial.trial_id, exc)
        self.tracker.end_run(run_id, status)

    def on_trial_complete(self, iteration, trials, trial, **info):
        self._finish(trial, "FINISHED")

    def on_trial_error(self, iteration, trials, trial, **info):
        err = None
        if getattr(trial, "error_file", None) and Path(trial.error_file).is_file():
            err = Path(trial.error_file).read_text()
        self._finish(trial, "FAILED", err or "trial raised")


# --------------------------------------------------------------------------------------
# Cluster checks
# --------------------------------------------------------------------------------------
def check_cluster_reach(storage: Path, tracking_uri: str) -> list[str]:
    """Problems that would stop remote workers from using the storage or the tracking store.

    A probe file written by the driver must be visible on every alive node, and an HTTP
    tracking server must answer from every node. A local sqlite/file store is refused
    when the probe file is not visible everywhere. Returns the problems (empty: fine).
    """
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = storage / f".u2rle-probe-{uuid.uuid4().hex}"
    probe.write_text("u2rle")
    sqlite_path = tracking_uri[len("sqlite:///"):] if tracking_uri.startswith("sqlite:///") else None
    if tracking_uri.startswith("file:"):
        sqlite_path = tracking_uri[len("file://"):]

    @ray.remote(num_cpus=0)
    def look(path: str, db_dir: str | None, uri: str | None) -> dict[str, Any]:
        import urllib.request

        out: dict[str, Any] = {"node": socket.gethostname(), "storage": Path(path).is_file()}
        if db_dir is not None:
            out["tracking"] = Path(db_dir).is_dir()
        if uri is not None:
            try:
                with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as r:
                    out["tracking"] = r.status == 200
            except OSError as exc:
                out["tracking"] = False
                out["tracking_error"] = str(exc)
        return out

    problems = []
    try:
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        refs = []
        for n in nodes:
            strategy = NodeAffinitySchedulingStrategy(node_id=n["NodeID"], soft=False)
            refs.append(look.options(scheduling_strategy=strategy).remote(
                str(probe), str(Path(sqlite_path).parent) if sqlite_path else None,
                tracking_uri if is_remote_uri(tracking_uri) else None))
        for n, res in zip(nodes, ray.get(refs, timeout=120), strict=True):
            where = f"node {n['NodeID'][:8]} ({n.get('NodeManagerAddress')})"
            if not res["storage"]:
                problems.append(f"{where} cannot see the storage path {storage}: use a shared file system "
                                "(NFS, Lustre...) mounted at the same path on every node")
            if "tracking" in res and not res["tracking"]:
                problems.append(f"{where} cannot reach the tracking store {tracking_uri}"
                                + (f" ({res.get('tracking_error')})" if res.get("tracking_error") else "")
                                + ": start an HTTP tracking server (mlflow server --host ...) and pass "
                                  "--tracking-uri http://HOST:PORT")
    finally:
        probe.unlink(missing_ok=True)
    return problems


def check_tracking_server(uri: str, timeout_s: float = 10.0) -> None:
    """Fail fast (instead of MLflow's long retries) when an HTTP tracking server is down."""
    import urllib.request

    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as r:
            if r.status == 200:
                return
            problem = f"HTTP {r.status}"
    except OSError as exc:
        problem = str(exc)
    raise ClusterUnreachable(f"the MLflow tracking server {uri} does not answer ({problem}); start one with "
                             "`u2rle mlflow-server` or `mlflow server --host 127.0.0.1 --port PORT`")


# --------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------
def _search_alg(space: SearchSpace, mode: str):
    from ray.tune.search import BasicVariantGenerator, ConcurrencyLimiter

    s = space.search
    points = space.starting_points()
    if s.searcher == "optuna" and space.params:
        import optuna
        from ray.tune.search.optuna import OptunaSearch

        dists = {d.key: d.to_optuna() for d in space.params}
        alg = OptunaSearch(space=dists, metric="objective", mode=mode, points_to_evaluate=points or None,
                           sampler=optuna.samplers.TPESampler(seed=s.seed))
        return ConcurrencyLimiter(alg, max_concurrent=s.max_concurrent), {}
    param_space = {d.key: d.to_tune() for d in space.params}
    if s.searcher == "grid":
        from ray import tune

        param_space = {d.key: tune.grid_search(list(d.args)) if d.kind in ("grid", "choice") else d.to_tune()
                       for d in space.params}
    return BasicVariantGenerator(points_to_evaluate=points or None, random_state=s.seed,
                                 max_concurrent=s.max_concurrent), param_space


FIDELITY = "refine/epoch"  # the scheduler's time axis: refinement epochs (initial epochs decide nothing)


def _scheduler(space: SearchSpace):
    """ASHA on the merged validation ``objective`` against the refinement epoch.

    Trials that reach ``max_t`` are not stopped for it (``stop_last_trials=False``): a
    trial must finish its merge to be comparable; the rungs decide alone.
    """
    sch = space.search.scheduler
    if sch.type == "none":
        return None
    from ray.tune.schedulers import ASHAScheduler

    return ASHAScheduler(time_attr=FIDELITY, grace_period=sch.grace_period, reduction_factor=sch.reduction_factor,
                         max_t=sch.max_t or 10_000, stop_last_trials=False)


def _init_ray(address: str | None, num_cpus: int | None) -> bool:
    """Connect to (or start) Ray; returns True when this call started a local instance."""
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, log_to_driver=True)
        return False
    ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=True)
    return True


def run_sweep(
    space_path: str | Path,
    tracking_uri: str | None = None,
    storage: str | Path = "runs/sweeps",
    experiment: str | None = None,
    name: str | None = None,
    address: str | None = None,
    resume: str | None = None,
    overrides: list[str] | None = None,
    num_samples: int | None = None,
    num_cpus: int | None = None,
    evaluate_test: bool = True,
    role: str = "sweep",
    extra_tags: dict[str, str] | None = None,
    param_space: dict[str, Any] | None = None,
    variants: dict[str, dict[str, Any]] | None = None,
    trial_fn: str | None = None,
    register_model: bool = True,
    model_name: str | None = None,
) -> SweepResult:
    """Run (or resume) a sweep; see the module docstring and ``u2rle sweep --help``."""
    import ray
    from ray import tune

    t0 = time.perf_counter()
    space = load_space(space_path)
    storage = Path(storage).expanduser().resolve()
    storage.mkdir(parents=True, exist_ok=True)
    tracking_uri = tracking_uri or default_tracking_uri(storage)
    experiment = experiment or space.name
    name = resume or name or f"{space.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    sweep_dir = storage / name
    if resume and not (sweep_dir / "tuner.pkl").is_file():
        raise FileNotFoundError(f"{sweep_dir}: no sweep named {resume!r} to resume under {storage}")
    overrides = list(overrides or [])
    if resume and (sweep_dir / "u2rle_sweep.json").is_file():
        saved = json.loads((sweep_dir / "u2rle_sweep.json").read_text())
        overrides = saved["overrides"]
        variants = saved.get("variants") or variants
        trial_fn = saved.get("trial_fn", trial_fn)
        space_path = saved["space_path"]
        space = load_space(space_path)
    space.trial_config({}, overrides)  # fail before starting anything if the overrides are bad
    objective = space.objective(overrides)
    mode = space.mode(overrides)  # derived from the objective; a contradicting search.mode is refused
    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "2")  # save the experiment often: resumable

    if is_remote_uri(tracking_uri):
        check_tracking_server(tracking_uri)
    started_ray = _init_ray(address, num_cpus)
    try:
        if address:
            problems = check_cluster_reach(storage, tracking_uri)
            if problems:
                raise ClusterUnreachable("the cluster cannot run this sweep:\n  - " + "\n  - ".join(problems))
        tracker = Tracker(tracking_uri, experiment)
        parent_tags = {"u2rle.role": role, "u2rle.sweep": name, "u2rle.space": str(space_path)}
        parent_id = tracker.start_run(name, parent_tags, reuse_tags={"u2rle.sweep": name, "u2rle.role": role})
        tracker.log_params(parent_id, {"space_file": str(space_path), "overrides": " ".join(overrides),
                                       **flatten_params(describe(space)), "search.mode": mode,
                                       "search.objective": objective.name})
        tracker.log_artifacts(parent_id, [space_path])
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / "u2rle_sweep.json").write_text(json.dumps(
            {"space_path": str(Path(space_path).resolve()), "overrides": overrides, "experiment": experiment,
             "tracking_uri": tracking_uri, "parent_run_id": parent_id, "variants": variants or {},
             "trial_fn": trial_fn}, indent=2))

        base = {"space_path": str(Path(space_path).resolve()), "overrides": overrides, "sweep_dir": str(sweep_dir),
                "log_level": logging.getLogger().level or None, "variants": variants or {}, "trial_fn": trial_fn}
        trainable = tune.with_resources(tune.with_parameters(tune_trial, base=base),
                                        {"cpu": space.resources.cpu, "gpu": space.resources.gpu})
        callback = MlflowDriverCallback(tracking_uri, experiment, parent_id, base, extra_tags)
        if resume:
            # the stored run config (and its pickled callback) come back with the experiment
            tuner = tune.Tuner.restore(str(sweep_dir), trainable=trainable, resume_unfinished=True,
                                       resume_errored=False)
        else:
            if param_space is not None:  # an explicit variant grid (ablations)
                from ray.tune.search import BasicVariantGenerator

                search_alg = BasicVariantGenerator(max_concurrent=space.search.max_concurrent)
            else:
                search_alg, param_space = _search_alg(space, mode)
            tuner = tune.Tuner(
                trainable,
                param_space=param_space,
                tune_config=tune.TuneConfig(metric="objective", mode=mode,
                                            num_samples=num_samples or space.search.num_samples,
                                            search_alg=search_alg, scheduler=_scheduler(space)),
                run_config=tune.RunConfig(
                    name=name, storage_path=str(storage), callbacks=[callback],
                    failure_config=tune.FailureConfig(max_failures=space.failure.max_failures),
                    checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
                    # experiment state reaches the storage every few seconds (Tune's default
                    # is 300 s): a killed driver resumes without re-running finished trials
                    sync_config=tune.SyncConfig(sync_period=STATE_SYNC_PERIOD_S), verbose=1),
            )
        grid = tuner.fit()

        best_trial_id, best_metrics, best_policy = None, {}, None
        best = choose_best(grid, sweep_dir, objective)
        if best is not None:
            best_trial_id = best.metrics.get("trial_id")
            best_metrics = {k: v for k, v in best.metrics.items() if k not in RAY_BOOKKEEPING}
            best_policy = json.loads((sweep_dir / "trials" / best_trial_id / "result.json").read_text())["policy"]
        n_errored = sum(1 for r in grid if r.error is not None)
        test_metrics: dict[str, Any] = {}
        if best_trial_id and trial_fn:
            evaluate_test = False  # a stub trial has no stages to score on test
        if best_trial_id:
            best_run = tracker.find_run(**{"u2rle.trial_id": best_trial_id, "mlflow.parentRunId": parent_id})
            tracker.set_tags(parent_id, {"u2rle.best_trial_id": best_trial_id,
                                         "u2rle.best_trial_run_id": best_run or "",
                                         "u2rle.objective": objective.name, "u2rle.mode": mode})
            params = {f"best.{k}": v for k, v in (best.config or {}).items() if not k.startswith("_")}
            params.update({f"best.merge.{k}": v for k, v in best_policy.items()})  # the policy the trial used
            tracker.log_params(parent_id, params)
            tracker.log_metrics(parent_id, {k: v for k, v in best_metrics.items()
                                            if k.startswith(("val/", "val_initial/", "val_refine/", "objective"))})
            if evaluate_test:
                test_metrics = _evaluate_on_test(sweep_dir / "trials" / best_trial_id, space)
                tracker.log_metrics(parent_id, test_metrics)
            trial_dir = sweep_dir / "trials" / best_trial_id
            tracker.log_artifacts(parent_id, [trial_dir / "merge_search.json", trial_dir / "policy_search.json",
                                              trial_dir / "policy_heatmap.png",
                                              trial_dir / "depth_error.png", trial_dir / "table.md"], "best_trial")
        model_uri = None
        if best_trial_id and register_model and not trial_fn:  # the best trial as a model, alias champion
            from pipelines.model_registry import register_sweep_best

            model_uri = register_sweep_best(tracking_uri, experiment, parent_id, sweep_dir, best_trial_id, model_name)
        stage_trainings = len(list((sweep_dir / "cache" / "stages").glob("*/DONE")))
        summary = {"name": name, "experiment": experiment, "best_trial_id": best_trial_id, "model_uri": model_uri,
                   "best_policy": best_policy, "best_metrics": best_metrics, "test_metrics": test_metrics,
                   "n_trials": len(grid), "n_errored": n_errored, "stage_trainings": stage_trainings,
                   "wall_s": time.perf_counter() - t0}
        (sweep_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        tracker.log_metrics(parent_id, {"time/sweep_wall_s": summary["wall_s"], "cache/stage_trainings":
                                        stage_trainings, "cache/trials": len(grid)})
        tracker.log_artifacts(parent_id, [sweep_dir / "summary.json"])
        tracker.end_run(parent_id, "FINISHED")
        return SweepResult(name, storage, experiment, parent_id, best_trial_id, best_metrics, best_policy,
                           test_metrics, len(grid), n_errored, stage_trainings, summary["wall_s"], model_uri)
    except BaseException:
        try:
            if "parent_id" in locals():
                tracker.end_run(parent_id, "FAILED")
        finally:
            raise
    finally:
        if started_ray:
            ray.shutdown()


def choose_best(grid, sweep_dir: Path, objective: Objective):
    """The best finished trial on the merged validation ``objective``, in its direction.

    Candidates are trials that ended without error *and* finished their merge (a
    ``result.json``; trials stopped early by the scheduler have none); their final
    ``val/<objective>`` is compared, and ties go to the first. Test metrics are never read.
    """
    candidates = []
    for res in grid:
        m = res.metrics or {}
        tid = m.get("trial_id")
        key = f"val/{objective.name}"
        if res.error is None and tid and key in m and (sweep_dir / "trials" / tid / "result.json").is_file():
            candidates.append((res, float(m[key])))
    i = objective.best_index([v for _, v in candidates])
    return None if i is None else candidates[i][0]


def _evaluate_on_test(trial_dir: Path, space: SearchSpace) -> dict[str, float]:
    """The best trial's stages and policy on the test split, run where the trial's resources are."""
    import ray

    @ray.remote(num_cpus=space.resources.cpu, num_gpus=space.resources.gpu)
    def _eval(path: str) -> dict[str, dict[str, Any]]:
        from pipelines.trial import evaluate_trial

        return evaluate_trial(path, "test")

    rows = ray.get(_eval.remote(str(trial_dir)))
    out: dict[str, float] = {}
    for prefix, row in (("test/", rows.get("merged", {})), ("test_initial/", rows.get("initial", {})),
                        ("test_refine/", rows.get("refine", {}))):
        for k, v in row.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out[prefix + k] = float(v)
    (trial_dir / "test_metrics.json").write_text(json.dumps(rows, indent=2, default=float))
    return out


def cleanup_sweep(storage: str | Path, name: str) -> None:
    """Remove a sweep's folder (results, cache)."""
    shutil.rmtree(Path(storage) / name, ignore_errors=True)
