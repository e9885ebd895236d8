"""MLflow tracking, from the driver only: one parent run per sweep, one child run per trial.

Runs are created and ended by the driver (never inside trial processes), so a trial that
crashes or is stopped early by ASHA still has its run ended (``FAILED`` or ``FINISHED``),
and trial processes never pay MLflow's import time. Tags that tools rely on:

- parent: ``u2rle.role = sweep``, ``u2rle.sweep = <name>``;
- child: ``u2rle.role = trial``, ``u2rle.trial_id``, ``mlflow.parentRunId = <parent id>``;
- ablation runs: ``u2rle.role = ablation`` (parent) with ``trial`` children tagged
  ``u2rle.variant`` and ``u2rle.seed``.

Re-attaching after a driver restart finds the parent by its sweep name and each child
by its trial id, so resuming a sweep never duplicates runs.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["Tracker", "default_tracking_uri", "flatten_params", "is_remote_uri"]

log = logging.getLogger(__name__)

# Metric prefixes u2rle emits; everything else in a Ray result (time_this_iter_s,
# training_iteration, pid, node_ip, ...) is Tune's bookkeeping and is not logged.
METRIC_PREFIXES = ("objective", "val/", "val_initial/", "val_refine/", "initial/", "refine/", "merge/", "test/",
                   "test_initial/", "test_refine/", "cache/", "time/")
MAX_PARAM_LEN = 6000


def default_tracking_uri(root: str | Path = ".") -> str:
    """A local sqlite store: ``sqlite:///<root>/mlflow.db``."""
    return f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def is_remote_uri(uri: str) -> bool:
    return uri.startswith(("http://", "https://", "databricks"))


def flatten_params(d: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config -> ``{"a.b.c": "value"}`` strings for MLflow params."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten_params(v, key + "."))
        else:
            s = str(v)
            out[key] = s if len(s) <= MAX_PARAM_LEN else s[: MAX_PARAM_LEN - 3] + "..."
    return out


def _metric_items(metrics: Mapping[str, Any]) -> Iterable[tuple[str, float]]:
    for k, v in metrics.items():
        if not k.startswith(METRIC_PREFIXES) or isinstance(v, bool):
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            yield k, f


class Tracker:
    """A thin MLflow client for u2rle's run layout (see the module docstring).

    The sqlite database and the experiment are created here, in the driver, before any
    trial starts (creating them concurrently races on the schema).
    """

    def __init__(self, tracking_uri: str, experiment: str) -> None:
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
        from mlflow.tracking import MlflowClient

        if tracking_uri.startswith("sqlite:///"):
            Path(tracking_uri[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
        self.uri = tracking_uri
        self.client = MlflowClient(tracking_uri=tracking_uri)
        exp = self.client.get_experiment_by_name(experiment)
        if exp is None:
            artifact_location = None
            if tracking_uri.startswith("sqlite:///"):
                # keep artifacts next to the database, not in the current directory
                artifact_location = (Path(tracking_uri[len("sqlite:///"):]).parent / "mlartifacts" /
                                     experiment).resolve().as_uri()
            self.experiment_id = self.client.create_experiment(experiment, artifact_location=artifact_location)
        else:
            self.experiment_id = exp.experiment_id
        self.experiment = experiment

    # ---- runs -----------------------------------------------------------------------
    def find_run(self, **tags: str) -> str | None:
        """The newest run of this experiment with all the given tag values, if any."""
        flt = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
        runs = self.client.search_runs([self.experiment_id], filter_string=flt, max_results=1,
                                       order_by=["attributes.start_time DESC"])
        return runs[0].info.run_id if runs else None

    def start_run(self, name: str, tags: Mapping[str, str], parent_id: str | None = None,
                  reuse_tags: Mapping[str, str] | None = None) -> str:
        """Create a run (or re-open the one matching ``reuse_tags``); returns its id."""
        if reuse_tags:
            found = self.find_run(**reuse_tags)
            if found is not None:
                self.client.update_run(found, status="RUNNING")
                return found
        all_tags = dict(tags)
        if parent_id:
            all_tags["mlflow.parentRunId"] = parent_id
        run = self.client.create_run(self.experiment_id, tags=all_tags, run_name=name)
        return run.info.run_id

    def end_run(self, run_id: str, status: str = "FINISHED") -> None:
        self.client.set_terminated(run_id, status=status)

    # ---- logging --------------------------------------------------------------------
    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        existing = self.client.get_run(run_id).data.params
        items = [Param(k, str(v)[:MAX_PARAM_LEN]) for k, v in params.items() if k not in existing]
        for i in range(0, len(items), 100):
            self.client.log_batch(run_id, params=items[i : i + 100])

    def log_metrics(self, run_id: str, metrics: Mapping[str, Any], step: int | None = None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(k, v, now, int(step or 0)) for k, v in _metric_items(metrics)]
        for i in range(0, len(items), 500):
            self.client.log_batch(run_id, metrics=items[i : i + 500])

    def set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(run_id, tags=[RunTag(k, str(v)[:5000]) for k, v in tags.items()])

    def log_artifacts(self, run_id: str, paths: Iterable[str | Path], artifact_path: str | None = None) -> int:
        n = 0
        for p in paths:
            p = Path(p)
            if p.is_file():
                self.client.log_artifact(run_id, str(p), artifact_path)
                n += 1
        return n

    def children(self, parent_id: str) -> list[Any]:
        return list(self.client.search_runs([self.experiment_id],
                                            filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'",
                                            max_results=5000))
