"""One trial in-process, without Ray: for debugging (breakpoints work), logged to MLflow
the same way as a sweep's trials (a run tagged ``u2rle.role = trial``)."""

from __future__ import annotations

import time
from pathlib import Path

from pipelines.space import load_space
from pipelines.storage import check_storage
from pipelines.tracking import Tracker, default_tracking_uri, flatten_params
from pipelines.trial import TrialResult, run_trial

__all__ = ["run_local_trial"]


def run_local_trial(space_path: str | Path, overrides: list[str] = (), tracking_uri: str | None = None,
                    experiment: str | None = None, storage: str | Path = "runs", name: str | None = None,
                    point: str = "paper", use_cache: bool = True, progress: bool = False,
                    register: bool = False, model_name: str | None = None) -> TrialResult:
    """Run the space's trial (at its paper starting point, or its fixed settings) with
    ``key=value`` overrides; returns the trial's result. The MLflow run ends FAILED if
    the trial raises (and the exception propagates). ``register``: also log the trial as an
    MLflow model registered as ``model_name`` (default ``u2rle-<experiment>``); its
    version is in ``<trial folder>/model.json`` (:mod:`pipelines.model_registry`)."""
    space = load_space(space_path)
    params = {}
    if point == "paper":
        points = space.starting_points()
        params = points[0] if points else {}
    cfg = space.trial_config(params, list(overrides))
    storage = Path(storage)
    check_storage(storage)  # a folder only (an s3:// URI here would become a local "s3:" folder)
    name = name or f"{space.name}-trial-{time.strftime('%Y%m%d-%H%M%S')}"
    workdir = storage / "trials" / name
    tracker = Tracker(tracking_uri or default_tracking_uri(storage), experiment or space.name)
    run_id = tracker.start_run(name, {"u2rle.role": "trial", "u2rle.trial_id": name, "u2rle.mode": "local",
                                      "u2rle.space": str(space_path)})
    tracker.log_params(run_id, flatten_params(cfg.resolved()))
    tracker.log_params(run_id, {f"sampled.{k}": v for k, v in params.items()})
    step = [0]

    def report(metrics, _checkpoint_dir) -> None:
        step[0] += 1
        tracker.log_metrics(run_id, metrics, step=step[0])

    try:
        res = run_trial(cfg, workdir, cache_root=(storage / "cache") if use_cache else workdir / "cache",
                        report=report, progress=progress)
    except BaseException as exc:
        tracker.set_tags(run_id, {"u2rle.error": f"{type(exc).__name__}: {exc}"})
        tracker.end_run(run_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        raise
    tracker.log_artifacts(run_id, res.artifacts + [str(workdir / "trial.json"), str(workdir / "result.json")])
    if register:
        from pipelines.model_registry import register_run_model

        register_run_model(tracker.uri, workdir, run_id, tracker.experiment, model_name)
    tracker.end_run(run_id, "FINISHED")
    return res
