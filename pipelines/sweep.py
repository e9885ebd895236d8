"""The distributed sweep: Ray Tune trials, an Optuna (TPE) searcher, MLflow from the driver.

    u2rle sweep --space search_spaces/debug.yaml                      # local, sqlite tracking
    u2rle sweep --space search_spaces/paper.yaml --address auto \\
        --storage /shared/u2rle --tracking-uri http://tracking:5000  # an existing Ray cluster
    u2rle sweep --space search_spaces/debug.yaml --resume debug-20261214-101500
    u2rle sweep --space search_spaces/debug.yaml --storage s3://bucket/sweeps  # object storage

Each trial is :func:`pipelines.trial.run_trial` (both stages, merge search, validation
metrics); this module only wraps it for Tune, reports its metrics (the one place that
calls ``tune.report``), attaches MLflow on the driver, picks the best trial on the
validation objective and evaluates that trial once on the test split. Stages are cached
content-addressed under ``<storage>/<name>/cache`` so trials that share a stage train it
once, and merge thresholds in the space are scored on cached predictions.

Storage (:mod:`pipelines.storage`) is checked before anything starts. On ``s3://`` storage
Ray Tune keeps its state in the bucket, the stage cache claims stages with leases, and
trial folders are uploaded by the trial and fetched by the driver. SIGINT / SIGTERM (and a
tracking outage past its deadline) stop the sweep cleanly: open MLflow runs end KILLED and
:class:`SweepInterrupted` carries the exact resume command.

Data-parallel stages (``shared.replicas: N``, :mod:`u2rle.distributed`): the space's
``resources`` are per replica, and Tune reserves ``N`` times them for each trial, as one
bundle on one node (:func:`trial_resources`). The trial process is rank 0 and spawns the
other replicas inside that reservation (``torch.multiprocessing``; each takes the
reserved CPUs / ``N`` threads, or one GPU). Ray stops them with the trial: its worker's
child processes are killed when the worker exits, and each replica also exits when its
parent is gone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import random
import shutil
import signal
import socket
import threading
import time
import uuid
import weakref
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ray.tune import Callback

from pipelines.space import SearchSpace, describe, load_space
from pipelines.storage import StorageLocation, check_storage, local_mirror, parse_storage
from pipelines.tracking import Tracker, TrackingOutage, default_tracking_uri, flatten_params, is_remote_uri
from u2rle.objectives import Objective

__all__ = ["SweepResult", "ClusterUnreachable", "SweepInterrupted", "run_sweep", "check_cluster_reach",
           "tune_trial", "resume_command", "read_sweep_record", "choose_best"]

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


class SweepInterrupted(RuntimeError):
    """The sweep stopped before its end (a signal, or a tracking outage past its deadline).

    Its state is saved; ``str(exc)`` says why and gives the resume command; ``exit_code``
    is 130 for SIGINT, 143 for SIGTERM and 75 (try again later) for a tracking outage.
    """

    def __init__(self, message: str, exit_code: int, resume: str) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.resume = resume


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
    sweep_dir, cache_root = _trial_storage(base)
    workdir = sweep_dir / "trials" / trial_id
    restarted = (workdir / "params.json").is_file()
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "params.json").write_text(json.dumps(params, indent=2, default=str))
    if restarted:
        log.info("trial %s restarts; finished stages come from the cache, a killed one resumes", trial_id)
    t_import = time.perf_counter()
    run = _trial_function(base.get("trial_fn"))
    timing = _trial_process_timing(entered, time.perf_counter() - t_import)
    try:
        run(cfg, workdir, cache_root=cache_root, report=_report_to_tune)
    finally:
        timing["run_trial_end"] = time.time()
        (workdir / "timing.json").write_text(json.dumps(timing, indent=1))
        _push_trial(base, workdir)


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
# Storage (a folder, or a bucket with a local mirror on each node)
# --------------------------------------------------------------------------------------
def _sweep_location(base: dict[str, Any]) -> StorageLocation | None:
    """The sweep's bucket location, or None for folder storage."""
    uri = base.get("sweep_uri")
    return parse_storage(uri) if uri and str(uri).startswith("s3://") else None


def _trial_storage(base: dict[str, Any]) -> tuple[Path, str | Path]:
    """This node's sweep folder and the stage cache's root (a folder or an ``s3://`` URI):
    ``base["cache_uri"]`` when the sweep names one (shared by sweeps), else ``<sweep>/cache``."""
    loc = _sweep_location(base)
    shared = base.get("cache_uri")
    if loc is None:
        return Path(base["sweep_dir"]), shared or Path(base["sweep_dir"]) / "cache"
    return local_mirror(loc), shared or loc.child("cache").uri


def _push_trial(base: dict[str, Any], workdir: Path) -> None:
    """Upload a trial folder to the bucket (nothing to do on folder storage)."""
    loc = _sweep_location(base)
    if loc is not None:
        loc.store().upload_dir(workdir, f"trials/{workdir.name}")


def _pull_trial(base: dict[str, Any], trial_id: str, with_stages: bool = False) -> Path:
    """This node's copy of a trial folder (fetched from the bucket when missing); with
    ``with_stages`` also its stages, and ``result.json``'s stage paths point at them."""
    loc = _sweep_location(base)
    sweep_dir, cache_root = _trial_storage(base)
    work = sweep_dir / "trials" / trial_id
    if loc is None:
        return work
    if not (work / "result.json").is_file() or with_stages:
        loc.store().download_dir(f"trials/{trial_id}", work)
    if with_stages and (work / "result.json").is_file():
        from pipelines.stage_cache import StageCache

        cache = StageCache(cache_root)
        res = json.loads((work / "result.json").read_text())
        for stage, ckpt in res["stages"].items():
            key = Path(ckpt).parent.name
            if not (cache.entry_dir(key) / "DONE").is_file():
                cache._fetch_entry(key)
            res["stages"][stage] = str(cache.entry_dir(key) / Path(ckpt).name)
        (work / "result.json").write_text(json.dumps(res, indent=2))
    return work


def _cache_uri(stage_cache: str | Path | None, saved: dict[str, Any] | None) -> str | None:
    """The stage cache a sweep shares with others (``--stage-cache``), kept across a resume."""
    if stage_cache is None:
        return (saved or {}).get("cache_uri")
    loc = check_storage(stage_cache)
    return loc.uri


def _save_sweep_file(sweep_loc: StorageLocation, sweep_dir: Path, name: str, data: dict[str, Any]) -> None:
    (sweep_dir / name).write_text(json.dumps(data, indent=2, default=str))
    if sweep_loc.is_remote:
        sweep_loc.store().put_file(name, sweep_dir / name)


def read_sweep_record(storage: str | Path, name: str) -> dict[str, Any] | None:
    """The saved ``u2rle_sweep.json`` of sweep ``name`` (from the folder or the bucket)."""
    loc = parse_storage(storage).child(name)
    if loc.is_remote:
        got = loc.store().get_bytes("u2rle_sweep.json")
        return json.loads(got[0]) if got else None
    f = Path(loc.local) / "u2rle_sweep.json"
    return json.loads(f.read_text()) if f.is_file() else None


def _sweep_saved(sweep_loc: StorageLocation) -> bool:
    """Whether Ray Tune's state of a sweep exists (``tuner.pkl``)."""
    if sweep_loc.is_remote:
        return sweep_loc.store().exists("tuner.pkl")
    return (Path(sweep_loc.local) / "tuner.pkl").is_file()


def resume_command(storage: StorageLocation, name: str, tracking_uri: str | None, address: str | None = None) -> str:
    """The exact command that continues a stopped sweep."""
    import shlex

    cmd = ["u2rle", "sweep", "--resume", name, "--storage", storage.uri]
    if tracking_uri:
        cmd += ["--tracking-uri", tracking_uri]
    if address:
        cmd += ["--address", address]
    return shlex.join(cmd)


# --------------------------------------------------------------------------------------
# Stopping cleanly (signals, tracking outages)
# --------------------------------------------------------------------------------------
class _StopSignals:
    """While active: SIGTERM acts like SIGINT (Ray Tune's handler saves the experiment
    state and stops its trials; outside ``fit`` it raises KeyboardInterrupt). Records
    which signal asked, and lets the tracker stop the sweep the same way."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.reason: str | None = None
        self._old: Any = None

    def __enter__(self) -> _StopSignals:
        import threading

        if threading.current_thread() is threading.main_thread():  # signals reach the main thread only
            self._old = signal.getsignal(signal.SIGTERM)
            signal.signal(signal.SIGTERM, self._on_term)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
            self._old = None

    def _on_term(self, signum, frame) -> None:
        self.signum = self.signum or signum
        self._interrupt(frame)

    def note_sigint(self) -> None:
        self.signum = self.signum or signal.SIGINT

    @staticmethod
    def tune_saw_sigint(before: Any) -> bool:
        """After ``fit``: whether Ray Tune's SIGINT handler caught a Ctrl-C (it ends ``fit``
        normally, with its trials ended, so nothing else tells). Tune installs its handler for
        ``fit`` and puts ``before`` back only when the signal arrives; a handler still installed
        means none came, and is replaced by ``before`` so that a later Ctrl-C is not lost."""
        if threading.current_thread() is not threading.main_thread() or \
                os.environ.get("TUNE_DISABLE_SIGINT_HANDLER", "0") not in ("", "0"):
            return False  # no handler of Tune's: a Ctrl-C raised KeyboardInterrupt as usual
        now = signal.getsignal(signal.SIGINT)
        if now is before:
            return True
        signal.signal(signal.SIGINT, before)
        return False

    def stop(self, reason: str) -> None:
        """Stop the sweep from inside (the tracker's outage deadline)."""
        self.reason = self.reason or reason
        self._interrupt(None)

    def _interrupt(self, frame) -> None:
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler) and handler is not signal.default_int_handler:
            handler(signal.SIGINT, frame)  # Ray Tune's: ends fit() after saving the state
        else:
            raise KeyboardInterrupt


def _stopped_trials(grid) -> list[str]:
    """Trials that did not reach an end state (the experiment was interrupted)."""
    trials = getattr(getattr(grid, "_experiment_analysis", None), "trials", None) or []
    return [t.trial_id for t in trials if t.status not in ("TERMINATED", "ERROR")]


def _end_interrupted(tracker: Tracker | None, parent_id: str | None, stop: _StopSignals,
                     resume: str) -> SweepInterrupted:
    """End every open run KILLED and build the exception that tells the user how to resume."""
    if stop.reason:
        why, code = stop.reason, 75
    else:
        signum = stop.signum or signal.SIGINT
        why, code = f"stopped by {signal.Signals(signum).name}", 128 + int(signum)
    if tracker is None:
        return SweepInterrupted(f"sweep stopped: {why}, before any trial started.\nResume with:\n  {resume}",
                                code, resume)
    for cb in list(MlflowDriverCallback.live):
        if cb.parent_id == parent_id:
            cb.kill_open_runs()
    if parent_id is not None:
        tracker.set_tags(parent_id, {"u2rle.status": "interrupted"})
        tracker.end_run(parent_id, "KILLED")
    try:
        tracker.flush(force=True)
    except Exception as exc:  # noqa: BLE001 - anything unsent stays queued for the resume
        log.warning("tracking: %s", exc)
    pending = len(tracker.queue) if tracker.queue is not None else 0
    msg = (f"sweep stopped: {why}. Its state is saved; open MLflow runs were ended KILLED"
           + (f" ({pending} tracking calls queued, sent on resume)" if pending else "")
           + f".\nResume with:\n  {resume}")
    return SweepInterrupted(msg, code, resume)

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
    dropped and re-created, and runs are found again by their tags after a restore. Runs
    re-attached after a restore are marked RUNNING again (a stopped sweep ended them
    KILLED). ``live`` holds the instances of this process (a restored experiment brings
    its own), so an interrupted driver can end their open runs.
    """

    live: weakref.WeakSet = weakref.WeakSet()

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
        self._ended: set[str] = set()
        self._reopened: set[str] = set()
        self._tracker: Tracker | None = None
        MlflowDriverCallback.live.add(self)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_tracker"] = None
        state["_reopened"] = set()
        return state

    def __setstate__(self, state: dict) -> None:
        state.setdefault("_ended", set())
        state.setdefault("_reopened", set())
        self.__dict__.update(state)
        MlflowDriverCallback.live.add(self)

    @property
    def tracker(self) -> Tracker:
        if self._tracker is None:
            self._tracker = Tracker.for_sweep(self.tracking_uri, self.experiment, self.sweep_dir / "tracking_queue")
        return self._tracker

    def kill_open_runs(self) -> None:
        """End the runs of trials still in progress as KILLED (the sweep is stopping)."""
        for trial_id, run_id in self._runs.items():
            if trial_id not in self._ended:
                self.tracker.set_tags(run_id, {"u2rle.status": "killed"})
                self.tracker.end_run(run_id, "KILLED")
                self._ended.add(trial_id)
                self._reopened.discard(trial_id)

    def _run_for(self, trial) -> str:
        run_id = self._runs.get(trial.trial_id)
        if run_id is not None and trial.trial_id not in self._reopened and trial.trial_id in self._ended:
            self.tracker.reopen(run_id)  # a resumed sweep runs this trial again
            self._ended.discard(trial.trial_id)
        if run_id is not None:
            self._reopened.add(trial.trial_id)
        if run_id is None:
            tags = {"u2rle.role": "trial", "u2rle.trial_id": trial.trial_id, **self.extra_tags}
            params = {k: v for k, v in trial.config.items() if not k.startswith("_")}
            tags.update({f"u2rle.{k[1:]}": str(v) for k, v in trial.config.items() if k.startswith("_")})
            run_id = self.tracker.start_run(trial.trial_id, tags, parent_id=self.parent_id,
                                            reuse_tags={"u2rle.trial_id": trial.trial_id,
                                                        "mlflow.parentRunId": self.parent_id})
            self._runs[trial.trial_id] = run_id
            self._reopened.add(trial.trial_id)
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
        try:
            work = _pull_trial(self.base, trial.trial_id)
        except Exception as exc:  # noqa: BLE001 - a missing trial folder must not keep a run RUNNING
            log.warning("trial %s: could not fetch its folder: %s", trial.trial_id, exc)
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
        self._ended.add(trial.trial_id)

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
def check_cluster_reach(storage: Path | StorageLocation, tracking_uri: str) -> list[str]:
    """Problems that would stop remote workers from using the storage or the tracking store.

    A probe file (an object, on a bucket) written by the driver must be visible on every
    alive node, and an HTTP tracking server must answer from every node. A local
    sqlite/file store is refused when the probe file is not visible everywhere. Returns
    the problems (empty: fine).
    """
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    bucket = storage if isinstance(storage, StorageLocation) and storage.is_remote else None
    probe_name = f".u2rle-probe-{uuid.uuid4().hex}"
    if bucket is not None:
        bucket.store().put_bytes(probe_name, b"u2rle")
        probe = Path(probe_name)
    else:
        storage = Path(storage.local) if isinstance(storage, StorageLocation) else Path(storage)
        probe = storage / probe_name
        probe.write_text("u2rle")
    sqlite_path = tracking_uri[len("sqlite:///"):] if tracking_uri.startswith("sqlite:///") else None
    if tracking_uri.startswith("file:"):
        sqlite_path = tracking_uri[len("file://"):]

    @ray.remote(num_cpus=0)
    def look(path: str, db_dir: str | None, uri: str | None, s3: str | None = None) -> dict[str, Any]:
        import urllib.request

        if s3 is not None:
            try:
                seen = parse_storage(s3).store().exists(path)
            except Exception as exc:  # noqa: BLE001 - no credentials / endpoint on that node
                seen, path = False, f"{path} ({exc})"
        else:
            seen = Path(path).is_file()
        out: dict[str, Any] = {"node": socket.gethostname(), "storage": seen}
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
                tracking_uri if is_remote_uri(tracking_uri) else None, bucket.uri if bucket else None))
        for n, res in zip(nodes, ray.get(refs, timeout=120), strict=True):
            where = f"node {n['NodeID'][:8]} ({n.get('NodeManagerAddress')})"
            if not res["storage"] and bucket is not None:
                problems.append(f"{where} cannot read the bucket {bucket.uri}: give every node the AWS_* "
                                "variables (credentials, AWS_ENDPOINT_URL) and network access to the store")
            elif not res["storage"]:
                problems.append(f"{where} cannot see the storage path {storage}: use a shared file system "
                                "(NFS, Lustre...) mounted at the same path on every node")
            if "tracking" in res and not res["tracking"]:
                problems.append(f"{where} cannot reach the tracking store {tracking_uri}"
                                + (f" ({res.get('tracking_error')})" if res.get("tracking_error") else "")
                                + ": start an HTTP tracking server (mlflow server --host ...) and pass "
                                  "--tracking-uri http://HOST:PORT")
    finally:
        if bucket is not None:
            bucket.store().delete(probe_name)
        else:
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


# The local instance's processes poll for each other's sockets every 100 ms instead of every
# second, with the same 10 s budget as Ray's defaults (10 x 1000 ms): the raylet's first
# connection to its object store often misses by a few milliseconds and then waited a whole
# second (ray.init 3.4-3.6 s instead of 2.4-2.6 s in about one start in four here).
LOCAL_RAY_START_ATTEMPTS = 3
LOCAL_RAY_ENV = {"RAY_raylet_client_connect_timeout_milliseconds": "100",
                 "RAY_raylet_client_num_connect_attempts": "100"}


def trial_resources(space: SearchSpace, overrides: list[str] | None = None) -> dict[str, float]:
    """What Tune reserves for one trial: the space's ``resources`` (one replica's) times the
    larger ``replicas`` of its two stages. A space may not sample ``replicas``: the
    reservation is made before a trial's values are known."""
    from u2rle.config import ConfigError

    sampled = [d.key for d in space.params if d.key.rsplit(".", 1)[-1] == "replicas"]
    if sampled:
        raise ConfigError(f"{space.path}: space: {sampled[0]}: replicas cannot be sampled (Tune reserves a "
                          f"trial's resources up front); set it in trial.shared or with --set")
    cfg = space.trial_config({}, overrides or [])
    n = max(cfg.stage_config("initial").replicas, cfg.stage_config("refine").replicas)
    return {"cpu": space.resources.cpu * n, "gpu": space.resources.gpu * n}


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
    for key, value in LOCAL_RAY_ENV.items():  # read by the processes ray.init starts; a user's own setting wins
        os.environ.setdefault(key, value)
    for attempt in range(1, LOCAL_RAY_START_ATTEMPTS + 1):
        try:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=bool(verbose),
                     **quiet)
            return True
        except Exception as exc:  # noqa: BLE001 - Ray raises a bare Exception for this
            # Ray gives a new node's raylet a fixed 30 s to register with its GCS; on a loaded
            # machine (several sweeps starting at once) it can miss that: start it afresh
            if "timed out during startup" not in str(exc) or attempt == LOCAL_RAY_START_ATTEMPTS:
                raise
            log.warning("sweep: the local Ray instance did not start in time (try %d of %d): starting it again",
                        attempt, LOCAL_RAY_START_ATTEMPTS)
            ray.shutdown()
            time.sleep(1.0 + random.random() * 4.0)  # spread the next tries of sweeps that started together
    return True


def _shutdown_ray_in_background() -> threading.Thread:
    """``ray.shutdown()`` in a thread (join it before returning): stopping the local Ray
    processes (~1.1 s) overlaps logging the results and registering the champion."""
    import ray

    t = threading.Thread(target=ray.shutdown, name="u2rle-ray-shutdown", daemon=True)
    t.start()
    return t


def _prewarm_registration_in_background() -> threading.Thread:
    """:func:`pipelines.model_registry.prewarm` in a daemon thread (nothing waits for it:
    a registration that starts first simply does the same work itself)."""
    from pipelines.model_registry import prewarm

    t = threading.Thread(target=prewarm, name="u2rle-registry-prewarm", daemon=True)
    t.start()
    return t


# --------------------------------------------------------------------------------------
# Console and experiment-state settings
# --------------------------------------------------------------------------------------
def _open_tracker_in_background(tracking_uri: str, experiment: str, queue_dir: Path) -> Future:
    """Open the sweep's MLflow tracker (import, schema creation of a new sqlite store, the
    experiment; its outage queue in ``queue_dir``) in a thread while Ray starts: the two
    took ~2-4 s each one after the other."""
    pool = ThreadPoolExecutor(1, thread_name_prefix="u2rle-mlflow-open")
    try:
        return pool.submit(Tracker.for_sweep, tracking_uri, experiment, queue_dir)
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
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # registering copies the model's files
    for name in ("mlflow", "alembic"):  # where it already was
        logging.getLogger(name).setLevel(logging.WARNING)
    # Tune's TensorBoard logger warns for every NaN it is given (an epoch's metric that is
    # undefined on its validation rooms, e.g. far-wall error without far walls): not news
    logging.getLogger("tensorboardX").setLevel(logging.ERROR)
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
    trial_fn: str | None = None,
    register_model: bool = True,
    model_name: str | None = None,
    stage_cache: str | Path | None = None,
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
    loc = check_storage(storage)  # unwritable, full, missing bucket, bad credentials: refused now
    storage = local_mirror(loc)
    tracking_uri = tracking_uri or default_tracking_uri(storage)
    experiment = experiment or space.name
    name = resume or name or f"{space.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    sweep_dir = storage / name
    sweep_loc = loc.child(name)
    if resume and not _sweep_saved(sweep_loc):
        raise FileNotFoundError(f"{sweep_loc}: no sweep named {resume!r} to resume under {loc}")
    overrides = list(overrides or [])
    saved = read_sweep_record(loc, name) if resume else None
    if saved:
        overrides = saved["overrides"]
        variants = saved.get("variants") or variants
        trial_fn = saved.get("trial_fn", trial_fn)
        space_path = saved["space_path"]
        space = load_space(space_path)
    space.trial_config({}, overrides)  # fail before starting anything if the overrides are bad
    objective = space.objective(overrides)
    mode = space.mode(overrides)  # derived from the objective; a contradicting search.mode is refused
    tune_verbose, console = _console(verbose, mode)
    sync = _sync_settings()

    if is_remote_uri(tracking_uri):
        check_tracking_server(tracking_uri)
    resume_cmd = resume_command(loc, name, tracking_uri if tracking_uri != default_tracking_uri(storage) else None,
                                address)
    sweep_dir.mkdir(parents=True, exist_ok=True)
    tracker_ready = _open_tracker_in_background(tracking_uri, experiment, sweep_dir / "tracking_queue")
    started_ray = _init_ray(address, num_cpus, verbose)
    stop = _StopSignals().__enter__()
    parent_id, tracker = None, None
    ray_stopping: threading.Thread | None = None
    try:
        if address:
            problems = check_cluster_reach(loc if loc.is_remote else storage, tracking_uri)
            if problems:
                raise ClusterUnreachable("the cluster cannot run this sweep:\n  - " + "\n  - ".join(problems))
        tracker = tracker_ready.result()
        tracker.on_deadline = lambda: stop.stop(tracker.outage_message())
        parent_tags = {"u2rle.role": role, "u2rle.sweep": name, "u2rle.space": str(space_path)}
        parent_id = tracker.start_run(name, parent_tags, reuse_tags={"u2rle.sweep": name, "u2rle.role": role})
        tracker.log_params(parent_id, {"space_file": str(space_path), "overrides": " ".join(overrides),
                                       **flatten_params(describe(space)), "search.mode": mode,
                                       "search.objective": objective.name})
        tracker.log_artifacts(parent_id, [space_path])
        _save_sweep_file(sweep_loc, sweep_dir, "u2rle_sweep.json",
                         {"space_path": str(Path(space_path).resolve()), "overrides": overrides,
                          "experiment": experiment, "tracking_uri": tracking_uri, "parent_run_id": parent_id,
                          "variants": variants or {}, "cache_uri": _cache_uri(stage_cache, saved),
                          "trial_fn": trial_fn})

        base = {"space_path": str(Path(space_path).resolve()), "overrides": overrides, "sweep_dir": str(sweep_dir),
                "log_level": logging.getLogger().level or None, "variants": variants or {},
                "sweep_uri": sweep_loc.uri, "cache_uri": _cache_uri(stage_cache, saved), "trial_fn": trial_fn}
        trainable = tune.with_resources(tune.with_parameters(tune_trial, base=base), trial_resources(space, overrides))
        callback = MlflowDriverCallback(tracking_uri, experiment, parent_id, base, extra_tags)
        callback._tracker = tracker  # the open client (not pickled with the experiment state)
        if resume:
            # the stored run config (and its pickled callback) come back with the experiment
            tuner = tune.Tuner.restore(sweep_loc.tune_path(), trainable=trainable, resume_unfinished=True,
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
                                            search_alg=search_alg, scheduler=_scheduler(space),
                                            # one trial process per slot, reused by the next trial:
                                            # no new Python + torch + u2rle imports per trial
                                            reuse_actors=True),
                run_config=tune.RunConfig(
                    name=name, storage_path=loc.tune_path(), callbacks=[callback, *console],
                    failure_config=tune.FailureConfig(max_failures=space.failure.max_failures),
                    verbose=tune_verbose, **sync),
            )
        registering = register_model and not trial_fn
        if registering:  # the driver waits while the trials run: do the registration's imports meanwhile
            _prewarm_registration_in_background()
        sigint_before = signal.getsignal(signal.SIGINT)
        with _tune_output(verbose):
            grid = tuner.fit()
        if stop.tune_saw_sigint(sigint_before):
            stop.note_sigint()
        if stop.signum is not None or stop.reason is not None or _stopped_trials(grid):
            stop.note_sigint()
            raise KeyboardInterrupt

        best_trial_id, best_metrics, best_policy = None, {}, None
        best = choose_best(grid, sweep_dir, objective)
        if best is not None:
            best_trial_id = best.metrics.get("trial_id")
            best_metrics = {k: v for k, v in best.metrics.items() if k not in RAY_BOOKKEEPING}
            result_json = _pull_trial(base, best_trial_id) / "result.json"
            best_policy = json.loads(result_json.read_text())["policy"]
        n_errored = sum(1 for r in grid if r.error is not None)
        test_metrics: dict[str, Any] = {}
        if best_trial_id and trial_fn:
            evaluate_test = False  # a stub trial has no stages to score on test
        if best_trial_id and evaluate_test:  # the last use of Ray
            test_metrics = _evaluate_on_test(sweep_dir / "trials" / best_trial_id, space, base)
        if started_ray:  # nothing below needs Ray: stop it while the results are logged and registered
            ray_stopping = _shutdown_ray_in_background()
        if best_trial_id:
            best_run = _trial_run_id(tracker, best_trial_id, parent_id)
            tracker.set_tags(parent_id, {"u2rle.best_trial_id": best_trial_id,
                                         "u2rle.best_trial_run_id": best_run or "",
                                         "u2rle.objective": objective.name, "u2rle.mode": mode})
            params = {f"best.{k}": v for k, v in (best.config or {}).items() if not k.startswith("_")}
            params.update({f"best.merge.{k}": v for k, v in best_policy.items()})  # the policy the trial used
            tracker.log_params(parent_id, params)
            tracker.log_metrics(parent_id, {k: v for k, v in best_metrics.items()
                                            if k.startswith(("val/", "val_initial/", "val_refine/", "objective"))})
            if test_metrics:
                tracker.log_metrics(parent_id, test_metrics)
            trial_dir = sweep_dir / "trials" / best_trial_id
            tracker.log_artifacts(parent_id, [trial_dir / "merge_search.json", trial_dir / "policy_search.json",
                                              trial_dir / "policy_heatmap.png",
                                              trial_dir / "depth_error.png", trial_dir / "table.md"], "best_trial")
        model_uri = None
        if best_trial_id and registering:  # the best trial as a model, alias champion
            from pipelines.model_registry import register_sweep_best

            _pull_trial(base, best_trial_id, with_stages=True)  # its stages on this node (bucket storage)
            try:
                model_uri = register_sweep_best(tracking_uri, experiment, parent_id, sweep_dir, best_trial_id,
                                                model_name)
            except Exception as exc:  # noqa: BLE001 - e.g. the tracking server is away: --resume registers it
                log.warning("the best trial was not registered as a model (%s); `u2rle sweep --resume %s` "
                            "registers it", exc, name)
                tracker.set_tags(parent_id, {"u2rle.model_error": str(exc)[-2000:]})
        from pipelines.stage_cache import StageCache

        stage_trainings = len(StageCache(_trial_storage(base)[1]).done_keys())
        summary = {"name": name, "experiment": experiment, "best_trial_id": best_trial_id, "model_uri": model_uri,
                   "objective": objective.name, "mode": mode,
                   "best_policy": best_policy, "best_metrics": best_metrics, "test_metrics": test_metrics,
                   "n_trials": len(grid), "n_errored": n_errored, "stage_trainings": stage_trainings,
                   "wall_s": time.perf_counter() - t0}
        _save_sweep_file(sweep_loc, sweep_dir, "summary.json", summary)
        tracker.log_metrics(parent_id, {"time/sweep_wall_s": summary["wall_s"], "cache/stage_trainings":
                                        stage_trainings, "cache/trials": len(grid)})
        tracker.log_artifacts(parent_id, [sweep_dir / "summary.json"])
        tracker.end_run(parent_id, "FINISHED")
        tracker.drain()  # an outage at the very end: wait for the server (up to the deadline)
        return SweepResult(name, storage, experiment, parent_id, best_trial_id, best_metrics, best_policy,
                           test_metrics, len(grid), n_errored, stage_trainings, summary["wall_s"], model_uri)
    except (KeyboardInterrupt, TrackingOutage) as exc:
        if isinstance(exc, TrackingOutage):
            stop.reason = stop.reason or str(exc)
        else:
            stop.note_sigint()
        raise _end_interrupted(tracker, parent_id, stop, resume_cmd) from None
    except BaseException:
        try:
            if parent_id is not None:
                tracker.end_run(parent_id, "FAILED")
        finally:
            raise
    finally:
        stop.__exit__(None, None, None)
        if ray_stopping is not None:
            ray_stopping.join()
        elif started_ray:
            ray.shutdown()


def _trial_run_id(tracker: Tracker, trial_id: str, parent_id: str) -> str | None:
    """The MLflow run of a trial: known to this driver's callback (also during a tracking
    outage, where a search cannot be made), else found by its tags."""
    for cb in list(MlflowDriverCallback.live):
        if trial_id in cb._runs:
            run_id = tracker.resolve(cb._runs[trial_id])
            return None if run_id.startswith("pending-") else run_id  # not created yet (outage)
    try:
        return tracker.find_run(**{"u2rle.trial_id": trial_id, "mlflow.parentRunId": parent_id})
    except Exception as exc:  # noqa: BLE001 - a read during an outage: the tag is left out
        log.warning("tracking: could not look up the run of trial %s: %s", trial_id, exc)
        return None


def choose_best(grid, sweep_dir: Path, objective: Objective):
    """The best finished trial on the merged validation ``objective``, in its direction.

    Candidates are trials that ended without error *and* finished their merge (their last
    result is the trial's final report; trials stopped early by the scheduler have none); their final
    ``val/<objective>`` is compared, and ties go to the first. Test metrics are never read.
    """
    candidates = []
    for res in grid:
        m = res.metrics or {}
        tid = m.get("trial_id")
        key = f"val/{objective.name}"
        if res.error is None and tid and key in m and "time/trial_s" in m:
            candidates.append((res, float(m[key])))
    i = objective.best_index([v for _, v in candidates])
    return None if i is None else candidates[i][0]


def _evaluate_on_test(trial_dir: Path, space: SearchSpace, base: dict[str, Any] | None = None
                      ) -> dict[str, float]:
    """The best trial's stages and policy on the test split, run where the trial's resources are."""
    import ray

    @ray.remote(num_cpus=space.resources.cpu, num_gpus=space.resources.gpu)
    def _eval(path: str, base: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
        from pipelines.trial import evaluate_trial

        if base is not None:
            path = str(_pull_trial(base, Path(path).name, with_stages=True))
        return evaluate_trial(path, "test")

    rows = ray.get(_eval.remote(str(trial_dir), base))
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
