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

import contextlib
import json
import logging
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ray.tune import Callback

from pipelines.space import SearchSpace, describe, load_space
from pipelines.tracking import Tracker, default_tracking_uri, flatten_params, is_remote_uri

__all__ = ["SweepResult", "ClusterUnreachable", "run_sweep", "check_cluster_reach", "tune_trial"]

log = logging.getLogger(__name__)

RAY_BOOKKEEPING = {"time_this_iter_s", "time_total_s", "timestamp", "training_iteration", "pid", "hostname",
                   "node_ip", "done", "time_since_restore", "iterations_since_restore", "checkpoint_dir_name",
                   "date", "trial_id", "experiment_tag", "should_checkpoint", "config"}


# How often the driver saves the experiment state (trial statuses, searcher) to the storage:
# a killed driver resumes from the last save without re-running the trials finished before
# it. Tune's default is 300 s (auto: max(10 s, 19 x the save time)); a save costs ~20-60 ms
# here, so every 5 s keeps resume close to the kill at < 1 % of the driver's time.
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


# --------------------------------------------------------------------------------------
# The Tune side (runs in trial processes)
# --------------------------------------------------------------------------------------
def _report_to_tune(metrics: dict[str, Any], checkpoint_dir: Path | None) -> None:
    """The single place u2rle reports to Ray Tune (its reporting API has moved before).

    No Tune checkpoint is attached: a trial's state lives in the stage cache (a restarted
    trial takes its finished stages from there and resumes a killed one), and with
    ``CheckpointConfig(num_to_keep=1)`` every reported checkpoint forced a blocking
    experiment-state sync on the driver (Ray's repeated "experiment state snapshotting"
    warnings, and ~0.1-0.3 s each).
    """
    import ray
    from ray import tune

    out = {k: v for k, v in metrics.items()}
    out["u2rle_node_id"] = ray.get_runtime_context().get_node_id()
    tune.report(out)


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

    entered = time.time()
    if base.get("log_level"):
        logging.basicConfig(level=base["log_level"])
    cfg = resolve_trial_config(base, params)
    trial_id = tune.get_context().get_trial_id()
    workdir = Path(base["sweep_dir"]) / "trials" / trial_id
    restarted = (workdir / "params.json").is_file()
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "params.json").write_text(json.dumps(params, indent=2, default=str))
    if restarted:
        log.info("trial %s restarts; finished stages come from the cache, a killed one resumes", trial_id)
    t_import = time.perf_counter()
    from pipelines.trial import run_trial

    timing = _trial_process_timing(entered, time.perf_counter() - t_import)
    try:
        run_trial(cfg, workdir, cache_root=Path(base["sweep_dir"]) / "cache", report=_report_to_tune)
    finally:
        timing["run_trial_end"] = time.time()
        (workdir / "timing.json").write_text(json.dumps(timing, indent=1))


_TRIALS_IN_THIS_PROCESS = 0


def _trial_process_timing(entered: float, import_s: float) -> dict[str, Any]:
    """When this trial process started, when the trial function was entered, how long the
    trial modules took to import, and how many trials this (reused) actor ran before."""
    global _TRIALS_IN_THIS_PROCESS
    _TRIALS_IN_THIS_PROCESS += 1
    try:
        ticks = os.sysconf("SC_CLK_TCK")
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        boot = next(float(ln.split()[1]) for ln in Path("/proc/stat").read_text().splitlines()
                    if ln.startswith("btime"))
        proc_start: float | None = boot + start_ticks / ticks
    except (OSError, ValueError, IndexError, StopIteration):
        proc_start = None
    return {"pid": os.getpid(), "process_start": proc_start, "function_entered": entered,
            "trial_import_s": import_s, "trial_in_process": _TRIALS_IN_THIS_PROCESS,
            "run_trial_start": time.time()}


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
            sampled = {f"sampled.{k}": v for k, v in params.items()}
            try:
                cfg = resolve_trial_config(self.base, dict(trial.config))
                # one round trip for the resolved config and the sampled values
                self.tracker.log_params(run_id, {**flatten_params(cfg.resolved()), **sampled})
            except Exception as exc:  # noqa: BLE001 - a bad config fails the trial, not the logging
                self.tracker.set_tags(run_id, {"u2rle.config_error": str(exc)})
                self.tracker.log_params(run_id, sampled)
        return run_id

    def on_trial_start(self, iteration, trials, trial, **info):
        self._run_for(trial)

    def on_trial_result(self, iteration, trials, trial, result, **info):
        metrics = {k: v for k, v in result.items() if k not in RAY_BOOKKEEPING}
        self.tracker.log_metrics(self._run_for(trial), metrics, step=int(result.get("training_iteration", 0)))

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
            files = [work / n for n in ("metrics.json", "table.md", "depth_error.png", "policy_search.json",
                                        "policy_heatmap.png", "trial.json", "result.json")]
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
def _search_alg(space: SearchSpace, num_samples_override: int | None):
    from ray.tune.search import BasicVariantGenerator, ConcurrencyLimiter

    s = space.search
    points = space.starting_points()
    if s.searcher == "optuna" and space.params:
        import optuna
        from ray.tune.search.optuna import OptunaSearch

        dists = {d.key: d.to_optuna() for d in space.params}
        alg = OptunaSearch(space=dists, metric="objective", mode=s.mode, points_to_evaluate=points or None,
                           sampler=optuna.samplers.TPESampler(seed=s.seed))
        return ConcurrencyLimiter(alg, max_concurrent=s.max_concurrent), {}
    param_space = {d.key: d.to_tune() for d in space.params}
    if s.searcher == "grid":
        from ray import tune

        param_space = {d.key: tune.grid_search(list(d.args)) if d.kind in ("grid", "choice") else d.to_tune()
                       for d in space.params}
    return BasicVariantGenerator(points_to_evaluate=points or None, random_state=s.seed,
                                 max_concurrent=s.max_concurrent), param_space


def _scheduler(space: SearchSpace):
    sch = space.search.scheduler
    if sch.type == "none":
        return None
    from ray.tune.schedulers import ASHAScheduler

    return ASHAScheduler(time_attr="training_iteration", grace_period=sch.grace_period,
                         reduction_factor=sch.reduction_factor, max_t=sch.max_t or 10_000)


def _init_ray(address: str | None, num_cpus: int | None, verbose: int = 1) -> bool:
    """Connect to (or start) Ray; returns True when this call started a local instance.

    The trial processes' own logs reach the driver's console only when ``verbose``; they
    are always in Ray's session logs (``/tmp/ray/session_latest/logs``).
    """
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if ray.is_initialized():
        return False
    quiet = {} if verbose else {"logging_level": logging.WARNING}
    if address:
        ray.init(address=address, log_to_driver=bool(verbose), **quiet)
        return False
    ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=bool(verbose), **quiet)
    return True


# --------------------------------------------------------------------------------------
# Console and experiment-state settings
# --------------------------------------------------------------------------------------
def _open_tracker_in_background(tracking_uri: str, experiment: str) -> Future:
    """Open the MLflow tracker (import, schema creation of a new sqlite store, the
    experiment) in a thread while Ray starts: the two took ~2-4 s each one after the other."""
    pool = ThreadPoolExecutor(1, thread_name_prefix="u2rle-mlflow-open")
    try:
        return pool.submit(Tracker, tracking_uri, experiment)
    finally:
        pool.shutdown(wait=False)


def _sync_settings() -> dict[str, Any]:
    """Experiment-state saving for :class:`ray.tune.RunConfig` (see ``STATE_SYNC_PERIOD_S``)."""
    from ray import tune

    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", str(STATE_SYNC_PERIOD_S))
    return {"sync_config": tune.SyncConfig(sync_period=STATE_SYNC_PERIOD_S),
            "checkpoint_config": tune.CheckpointConfig(num_to_keep=1)}


def _console(verbose: int, mode: str) -> tuple[int, list]:
    """Tune's verbosity and the console callbacks: u2rle's compact table by default, Ray's
    own tables and the trials' logs with ``verbose``. Library INFO lines (Optuna's study,
    MLflow's schema creation) are shown only with ``verbose``."""
    if verbose:
        return 1, []
    import optuna

    from pipelines.progress import ConsoleTable

    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # read when mlflow is first imported
    for name in ("mlflow", "alembic"):  # where it already was
        logging.getLogger(name).setLevel(logging.WARNING)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return 0, [ConsoleTable(metric="objective", mode=mode)]


@contextlib.contextmanager
def _tune_output(verbose: int) -> Iterator[None]:
    """Without ``verbose``, Tune's legacy output path, which prints nothing at verbosity 0
    (its newer engine prints an experiment banner even when silent)."""
    if verbose:
        yield
        return
    old = os.environ.get("RAY_AIR_NEW_OUTPUT")
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("RAY_AIR_NEW_OUTPUT", None)
        else:
            os.environ["RAY_AIR_NEW_OUTPUT"] = old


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
    verbose: int = 0,
) -> SweepResult:
    """Run (or resume) a sweep; see the module docstring and ``u2rle sweep --help``.

    ``verbose=0`` prints a compact table of trial events (:mod:`pipelines.progress`);
    ``verbose>=1`` prints Ray Tune's own progress tables and the trial processes' logs.
    """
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
        space_path = saved["space_path"]
        space = load_space(space_path)
    space.trial_config({}, overrides)  # fail before starting anything if the overrides are bad
    tune_verbose, console = _console(verbose, space.search.mode)
    sync = _sync_settings()

    if is_remote_uri(tracking_uri):
        check_tracking_server(tracking_uri)
    tracker_ready = _open_tracker_in_background(tracking_uri, experiment)
    started_ray = _init_ray(address, num_cpus, verbose)
    try:
        if address:
            problems = check_cluster_reach(storage, tracking_uri)
            if problems:
                raise ClusterUnreachable("the cluster cannot run this sweep:\n  - " + "\n  - ".join(problems))
        tracker = tracker_ready.result()
        parent_tags = {"u2rle.role": role, "u2rle.sweep": name, "u2rle.space": str(space_path)}
        parent_id = tracker.start_run(name, parent_tags, reuse_tags={"u2rle.sweep": name, "u2rle.role": role})
        tracker.log_params(parent_id, {"space_file": str(space_path), "overrides": " ".join(overrides),
                                       **flatten_params(describe(space))})
        tracker.log_artifacts(parent_id, [space_path])
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / "u2rle_sweep.json").write_text(json.dumps(
            {"space_path": str(Path(space_path).resolve()), "overrides": overrides, "experiment": experiment,
             "tracking_uri": tracking_uri, "parent_run_id": parent_id, "variants": variants or {}}, indent=2))

        base = {"space_path": str(Path(space_path).resolve()), "overrides": overrides, "sweep_dir": str(sweep_dir),
                "log_level": logging.getLogger().level or None, "variants": variants or {}}
        trainable = tune.with_resources(tune.with_parameters(tune_trial, base=base),
                                        {"cpu": space.resources.cpu, "gpu": space.resources.gpu})
        callback = MlflowDriverCallback(tracking_uri, experiment, parent_id, base, extra_tags)
        callback._tracker = tracker  # the open client (not pickled with the experiment state)
        if resume:
            # the stored run config (and its pickled callback) come back with the experiment
            tuner = tune.Tuner.restore(str(sweep_dir), trainable=trainable, resume_unfinished=True,
                                       resume_errored=False)
        else:
            if param_space is not None:  # an explicit variant grid (ablations)
                from ray.tune.search import BasicVariantGenerator

                search_alg = BasicVariantGenerator(max_concurrent=space.search.max_concurrent)
            else:
                search_alg, param_space = _search_alg(space, num_samples)
            tuner = tune.Tuner(
                trainable,
                param_space=param_space,
                tune_config=tune.TuneConfig(metric="objective", mode=space.search.mode,
                                            num_samples=num_samples or space.search.num_samples,
                                            search_alg=search_alg, scheduler=_scheduler(space),
                                            # one trial process per slot, reused by the next trial:
                                            # no new Python + torch + u2rle imports per trial
                                            reuse_actors=True),
                run_config=tune.RunConfig(
                    name=name, storage_path=str(storage), callbacks=[callback, *console],
                    failure_config=tune.FailureConfig(max_failures=space.failure.max_failures),
                    verbose=tune_verbose, **sync),
            )
        with _tune_output(verbose):
            grid = tuner.fit()

        best_trial_id, best_metrics, best_policy = None, {}, None
        candidates = []
        for res in grid:
            m = res.metrics or {}
            if res.error is None and "val/depth_err_mean" in m and m.get("objective") is not None:
                candidates.append(res)
        if candidates:
            sign = 1 if space.search.mode == "min" else -1
            best = min(candidates, key=lambda r: sign * float(r.metrics["objective"]))
            best_trial_id = best.metrics.get("trial_id")
            best_metrics = {k: v for k, v in best.metrics.items() if k not in RAY_BOOKKEEPING}
            result_json = sweep_dir / "trials" / best_trial_id / "result.json"
            best_policy = json.loads(result_json.read_text())["policy"]
        n_errored = sum(1 for r in grid if r.error is not None)
        test_metrics: dict[str, Any] = {}
        if best_trial_id:
            tracker.set_tags(parent_id, {"u2rle.best_trial_id": best_trial_id})
            params = {f"best.{k}": v for k, v in (best.config or {}).items() if not k.startswith("_")}
            params.update({f"best.merge.{k}": v for k, v in best_policy.items()})  # the policy the trial used
            tracker.log_params(parent_id, params)
            tracker.log_metrics(parent_id, {k: v for k, v in best_metrics.items()
                                            if k.startswith(("val/", "val_initial/", "val_refine/", "objective"))})
            if evaluate_test:
                test_metrics = _evaluate_on_test(sweep_dir / "trials" / best_trial_id, space)
                tracker.log_metrics(parent_id, test_metrics)
            trial_dir = sweep_dir / "trials" / best_trial_id
            tracker.log_artifacts(parent_id, [trial_dir / "policy_search.json", trial_dir / "policy_heatmap.png",
                                              trial_dir / "depth_error.png", trial_dir / "table.md"], "best_trial")
        stage_trainings = len(list((sweep_dir / "cache" / "stages").glob("*/DONE")))
        summary = {"name": name, "experiment": experiment, "best_trial_id": best_trial_id,
                   "best_policy": best_policy, "best_metrics": best_metrics, "test_metrics": test_metrics,
                   "n_trials": len(grid), "n_errored": n_errored, "stage_trainings": stage_trainings,
                   "wall_s": time.perf_counter() - t0}
        (sweep_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        tracker.log_metrics(parent_id, {"time/sweep_wall_s": summary["wall_s"], "cache/stage_trainings":
                                        stage_trainings, "cache/trials": len(grid)})
        tracker.log_artifacts(parent_id, [sweep_dir / "summary.json"])
        tracker.end_run(parent_id, "FINISHED")
        return SweepResult(name, storage, experiment, parent_id, best_trial_id, best_metrics, best_policy,
                           test_metrics, len(grid), n_errored, stage_trainings, summary["wall_s"])
    except BaseException:
        try:
            if "parent_id" in locals():
                tracker.end_run(parent_id, "FAILED")
        finally:
            raise
    finally:
        if started_ray:
            ray.shutdown()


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
