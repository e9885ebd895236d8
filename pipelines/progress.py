"""A compact sweep console: one short line per trial event, and where the time goes.

:class:`ConsoleTable` is a Ray Tune callback that prints a live table (a header, then a
row when a trial starts, finishes a stage epoch, ends or fails)::

    trial     state       stage    epoch  objective       best
    780a362c  RUNNING     -            -          -          -
    780a362c  RUNNING     initial      1     0.4113          -
    780a362c  TERMINATED  merged       -     0.3012     0.3012

The driver's own tables and the trial processes' logs are Ray's verbose output (``u2rle
-v sweep``). :func:`method_summary` is the sweep summary's line on the method: the best
trial's merged model against its two stages on validation, and the share of columns merged.
:class:`Timings` collects named durations (MLflow calls, Ray start) for the overhead profile
of ``benchmarks/bench_sweep.py``.
"""

from __future__ import annotations

import math
import sys
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ray.tune import Callback

__all__ = ["ConsoleTable", "Timings", "format_row", "method_summary", "HEADER"]

COLUMNS = (("trial", 8, "<"), ("state", 10, "<"), ("stage", 8, "<"), ("epoch", 5, ">"), ("objective", 10, ">"),
           ("best", 10, ">"))


def _cell(value: Any, width: int, align: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        text = "-"
    elif isinstance(value, float):
        text = f"{value:.4g}" if abs(value) >= 1e4 or (value != 0 and abs(value) < 1e-3) else f"{value:.4f}"
    else:
        text = str(value)
    return f"{text[:width]:{align}{width}}"


def format_row(*values: Any) -> str:
    """One console row: trial, state, stage, epoch, objective, best (``-`` where unknown)."""
    return "  ".join(_cell(v, w, a) for v, (_, w, a) in zip(values, COLUMNS, strict=True)).rstrip()


HEADER = format_row(*(name for name, _, _ in COLUMNS))


def _short(trial_id: str) -> str:
    return trial_id.rsplit("_", 1)[-1][:8]


class ConsoleTable(Callback):
    """Print a row per trial event (see the module docstring); picklable with the experiment.

    Args:
        metric: the objective's key in a trial's results.
        mode: ``"min"`` or ``"max"`` (for "best so far").
        final_key: a key present only in a trial's final (merged) result.
    """

    def __init__(self, metric: str = "objective", mode: str = "min", final_key: str = "val/depth_err_mean") -> None:
        self.metric = metric
        self.mode = mode
        self.final_key = final_key
        self.best: float | None = None
        self._header_done = False

    def _print(self, line: str) -> None:
        if not self._header_done:
            print(HEADER, file=sys.stdout, flush=True)
            self._header_done = True
        print(line, file=sys.stdout, flush=True)

    def _better(self, value: float) -> bool:
        if value is None or math.isnan(value):
            return False
        return self.best is None or (value < self.best if self.mode == "min" else value > self.best)

    @staticmethod
    def _stage(result: dict[str, Any]) -> tuple[str | None, int | None]:
        for stage in ("refine", "initial"):
            if f"{stage}/epoch" in result:
                return stage, int(result[f"{stage}/epoch"])
        return None, None

    def on_trial_start(self, iteration, trials, trial, **info):
        self._print(format_row(_short(trial.trial_id), "RUNNING", None, None, None, self.best))

    def on_trial_result(self, iteration, trials, trial, result, **info):
        value = result.get(self.metric)
        value = float(value) if isinstance(value, (int, float)) else None
        if self.final_key in result:  # the merged result: printed when the trial ends
            if value is not None and self._better(value):
                self.best = value
            return
        stage, epoch = self._stage(result)
        self._print(format_row(_short(trial.trial_id), "RUNNING", stage, epoch, value, self.best))

    def on_trial_complete(self, iteration, trials, trial, **info):
        last = trial.last_result or {}
        value = last.get(self.metric) if self.final_key in last else None
        state = "TERMINATED" if self.final_key in last else "STOPPED"  # e.g. by ASHA before its merge
        self._print(format_row(_short(trial.trial_id), state, "merged" if value is not None else None, None,
                               value, self.best))

    def on_trial_error(self, iteration, trials, trial, **info):
        msg = ""
        err = getattr(trial, "error_file", None)
        if err and Path(err).is_file():
            lines = [ln for ln in Path(err).read_text().splitlines() if ln.strip()]
            msg = lines[-1].strip() if lines else ""
        self._print(format_row(_short(trial.trial_id), "ERROR", None, None, None, self.best)
                    + (f"  {msg[:160]}" if msg else ""))


def _objective_of(metrics: Mapping[str, Any]) -> str:
    """The name of the objective a trial's final ``objective`` is (the ``val/<name>`` equal to it)."""
    from u2rle.objectives import OBJECTIVES

    value = metrics.get("objective")
    for name in OBJECTIVES:
        if isinstance(value, (int, float)) and metrics.get(f"val/{name}") == value:
            return name
    return "depth_err_mean"


def method_summary(metrics: Mapping[str, Any], objective: str | None = None) -> str:
    """One line: a trial's merged model vs its initial and refinement stages on validation.

    ``metrics`` is a trial's final result (``val/``, ``val_initial/``, ``val_refine/`` keys);
    ``objective`` the name it was selected on (default: the one its ``objective`` equals)::

        val depth_err_mean (lower is better): merged 0.8123 vs initial 0.8740 vs refinement 0.9012
        (merged 7.1 % better than initial), 23.4 % of columns merged; iou2d 52.1 / 49.3 / 47.0 %
    """
    from u2rle.objectives import get_objective

    name = objective or _objective_of(metrics)
    spec = get_objective(name)
    merged, initial, refine = (float(metrics.get(f"{p}/{name}", math.nan))
                               for p in ("val", "val_initial", "val_refine"))
    if math.isfinite(merged) and math.isfinite(initial) and initial != 0:
        gain = spec.sign() * (initial - merged) / abs(initial)
        verdict = (f"merged {100 * abs(gain):.1f} % {'better' if gain > 0 else 'worse'} than initial" if gain
                   else "merged equal to initial")
    else:
        verdict = "merged vs initial: not comparable"
    line = (f"val {name} ({'higher' if spec.higher_is_better else 'lower'} is better): merged {merged:.4f} vs "
            f"initial {initial:.4f} vs refinement {refine:.4f} ({verdict})")
    frac = metrics.get("val/merged_frac")
    if isinstance(frac, (int, float)) and math.isfinite(frac):
        line += f", {100 * frac:.1f} % of columns merged"
    ious = [metrics.get(f"{p}/iou2d") for p in ("val", "val_initial", "val_refine")]
    if name != "iou2d" and all(isinstance(v, (int, float)) for v in ious):
        line += "; iou2d " + " / ".join(f"{100 * v:.1f}" for v in ious) + " %"
    return line


class Timings:
    """Named wall-clock totals: ``with timings("mlflow"):`` adds the block's seconds."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.totals[name] += time.perf_counter() - t0
            self.counts[name] += 1

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"s": round(v, 4), "calls": self.counts[k]} for k, v in sorted(self.totals.items())}
