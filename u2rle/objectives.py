"""The one registry of the objectives u2rle selects on, with their directions.

Every choice the project makes on a number reads its direction here: the merge-threshold
search (:func:`u2rle.merge.search_policy`), checkpoint selection in training
(``select_metric``), the sweep's searcher and scheduler (``search.mode`` is derived from
``merge.objective``), the best-trial choice and the report's colour scales. A name not
in :data:`OBJECTIVES` is refused where it is configured, never silently replaced.

Each objective is computed by :class:`u2rle.metrics.LayoutEvaluator` on the **validation**
split (selection never reads test):

=================== ======= ====== ===================================================
name                better  unit   computed on
=================== ======= ====== ===================================================
``depth_err_mean``  lower   m      pooled mean ``|d_pred - d_gt|`` over valid columns
``far_depth_err``   lower   m      the same over columns with ``d_gt >= 5 m``
``iou2d``           higher  1      mean per-panorama 2D IoU of the floor polygons
``iou3d``           higher  1      mean per-panorama 3D IoU (heights from the ceiling)
``area_err_m2``     lower   m²     mean absolute floor-area error
``floor_px_err``    lower   px     mean floor-boundary error in pixels
``loss``            lower   1      the stage's own training loss on validation
``far_depth_err_safe`` lower m     ``far_depth_err`` of a merge, subject to
                                   :data:`NEAR_SAFE` (constrained; see below)
=================== ======= ====== ===================================================

``search`` marks the objectives the vectorised merge-threshold search can score
(:class:`u2rle.merge.PolicyScorer`); the others can select checkpoints only.

**Constrained objectives** (``constraint`` set) rank merge policies that cannot sacrifice
the near walls: a policy whose merged error in any near depth bin (labels 1..4,
ground truth 0-4 m, as :func:`u2rle.metrics.depth_bin_labels`) exceeds the initial
stage's by more than the relative tolerance is **infeasible**; its value is ``+inf``
(never chosen while a feasible one exists). Among feasible policies the base objective
(``far_depth_err``) decides. Merging nothing is always feasible, so the searches
(:func:`u2rle.selection.search_merge_policy`) keep the paper's 0.2 m / 5 m and "merge
nothing" as candidates: when no policy the search may choose is feasible, the better
feasible one of those two is taken. The value needs the initial stage as its reference,
so a constrained objective selects merges (``merge.objective``), never a stage alone
(``select_metric``). :func:`policy_objectives` lists what ``merge.objective`` accepts.

``defined_on = "far"`` marks objectives defined only where validation has a column with
ground truth ``>= FAR_DEPTH_M`` (5 m); training refuses such a ``select_metric`` on
validation data without one before it starts, or uses ``select_fallback``
(:func:`u2rle.selection.resolve_selection`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["Objective", "NearBinConstraint", "NEAR_SAFE", "OBJECTIVES", "get_objective", "merge_objectives",
           "policy_objectives", "select_objectives", "add_constrained_values", "STAGE_DEFAULT_SELECT"]

NEAR_BINS = (1, 2, 3, 4)  # depth-bin labels of the near walls: ground truth 0-4 m
NEAR_REL_TOL = 0.01  # a near bin may be at most 1 % worse than the initial stage's (relative)


@dataclass(frozen=True)
class NearBinConstraint:
    """No near depth bin of a merge worse than the initial stage's by more than ``rel_tol``.

    Bin ``k`` is feasible when ``err_k(merged) <= (1 + rel_tol) * err_k(initial)``; a bin
    without columns (NaN) cannot be violated. ``excess`` is ``err_k(merged) /
    err_k(initial) - 1`` (relative), so ``excess <= rel_tol`` is the rule.
    """

    bins: tuple[int, ...] = NEAR_BINS
    rel_tol: float = NEAR_REL_TOL

    def excess(self, merged: Mapping[str, Any], initial: Mapping[str, Any]) -> dict[int, float]:
        """``{bin: err_merged / err_initial - 1}`` from two evaluator rows (NaN: empty bin)."""
        out = {}
        for k in self.bins:
            m, i = float(merged.get(f"depth_err_{k}m", math.nan)), float(initial.get(f"depth_err_{k}m", math.nan))
            out[k] = (m / i - 1.0 if i > 0 else (0.0 if m <= i else math.inf)) if math.isfinite(m + i) else math.nan
        return out

    def feasible(self, merged: Mapping[str, Any], initial: Mapping[str, Any]) -> bool:
        return all(not (e > self.rel_tol) for e in self.excess(merged, initial).values())

    def bin_feasible(self, merged_err: Any, initial_err: Any) -> Any:
        """Vectorised rule for one bin: ``merged_err`` (any shape) against the scalar initial error."""
        import numpy as np

        m = np.asarray(merged_err, dtype=np.float64)
        i = float(initial_err)
        if not math.isfinite(i):  # an empty bin cannot be violated
            return np.ones(m.shape, dtype=bool)
        return ~(m > (1.0 + self.rel_tol) * i)

    def describe(self) -> str:
        lo, hi = min(self.bins) - 1, max(self.bins)
        return (f"every depth bin {lo}-{hi} m (labels {', '.join(map(str, self.bins))}) of the merge at most "
                f"{100 * self.rel_tol:g} % worse than the initial stage's, on validation; an infeasible policy "
                "is never chosen while a feasible one exists (the paper's 0.2 m / 5 m and merging nothing "
                "are always candidates)")


NEAR_SAFE = NearBinConstraint()


@dataclass(frozen=True)
class Objective:
    """One selectable number: its direction, unit and what it is computed on."""

    name: str
    higher_is_better: bool
    unit: str
    description: str
    search: bool = False  # the merge-threshold search can score it
    defined_on: str = "all"  # "far": undefined where validation has no column with d_gt >= 5 m
    constraint: NearBinConstraint | None = None  # constrained objective: feasibility against the initial stage
    base: str | None = None  # the objective a constrained one ranks feasible policies by

    def value(self, row: Mapping[str, Any], initial: Mapping[str, Any] | None = None) -> float:
        """This objective of one evaluator row; constrained: the base, or ``+inf`` when infeasible.

        ``initial``: the initial stage's row of the same panoramas (needed when constrained).
        """
        if self.constraint is None:
            return float(row.get(self.name, math.nan))
        if initial is None:
            raise ValueError(f"{self.name} is constrained against the initial stage: pass its row")
        return float(row.get(self.base, math.nan)) if self.constraint.feasible(row, initial) else math.inf

    def rule(self) -> str:
        """The selection rule in words (reports)."""
        d = "highest" if self.higher_is_better else "lowest"
        if self.constraint is None:
            return f"{d} validation {self.name}"
        return f"{d} validation {self.base} subject to {self.constraint.describe()}"

    @property
    def mode(self) -> str:
        """``"max"`` or ``"min"`` (Ray Tune / Optuna spelling)."""
        return "max" if self.higher_is_better else "min"

    def sign(self) -> float:
        """+1 where lower is better, -1 where higher is: ``sign * value`` is minimised."""
        return -1.0 if self.higher_is_better else 1.0

    def key(self, value: float) -> float:
        """Sort key (smaller is better); NaN and infinities sort last."""
        v = float(value)
        return self.sign() * v if math.isfinite(v) else math.inf

    def is_better(self, a: float, b: float) -> bool:
        """``a`` strictly better than ``b`` (a non-finite ``a`` never is)."""
        return self.key(a) < self.key(b)

    def best_index(self, values: Sequence[float]) -> int | None:
        """Index of the best finite value (first on ties); ``None`` when none is finite."""
        best = None
        for i, v in enumerate(values):
            if math.isfinite(float(v)) and (best is None or self.is_better(v, values[best])):
                best = i
        return best

    def worst(self) -> float:
        """A value every finite value beats (initial 'best so far')."""
        return -math.inf if self.higher_is_better else math.inf


OBJECTIVES: dict[str, Objective] = {
    o.name: o
    for o in (
        Objective("depth_err_mean", False, "m", "pooled mean |d_pred - d_gt| over valid validation columns", True),
        Objective("far_depth_err", False, "m", "pooled mean depth error over validation columns with d_gt >= 5 m",
                  True, defined_on="far"),
        Objective("iou2d", True, "1", "mean per-panorama 2D IoU of the floor polygons on validation", True),
        Objective("iou3d", True, "1", "mean per-panorama 3D IoU on validation"),
        Objective("area_err_m2", False, "m^2", "mean absolute floor-area error on validation"),
        Objective("floor_px_err", False, "px", "mean floor-boundary error in pixels on validation"),
        Objective("loss", False, "1", "the stage's own loss on the validation split"),
        Objective("far_depth_err_safe", False, "m",
                  "far_depth_err of the merge subject to no 1-4 m bin worse than the initial stage's by more than "
                  f"{100 * NEAR_REL_TOL:g} % (infeasible: +inf)", defined_on="far", constraint=NEAR_SAFE,
                  base="far_depth_err"),
    )
}

# what a stage trained on its own selects its best checkpoint on: the initial stage is
# the near-wall model; the refinement stage exists for distant walls
STAGE_DEFAULT_SELECT = {"initial": "depth_err_mean", "refine": "far_depth_err"}


def get_objective(name: str, where: str = "objective", allowed: Iterable[str] | None = None) -> Objective:
    """The registered objective ``name``; ``ValueError`` naming ``where`` otherwise."""
    names = sorted(allowed) if allowed is not None else sorted(OBJECTIVES)
    if name not in OBJECTIVES or name not in names:
        raise ValueError(f"{where}: unknown objective {name!r}; choose one of {', '.join(names)}")
    return OBJECTIVES[name]


def merge_objectives() -> list[str]:
    """Names the vectorised scorer (:class:`u2rle.merge.PolicyScorer`) can optimise."""
    return [n for n, o in OBJECTIVES.items() if o.search]


def policy_objectives() -> list[str]:
    """Names ``merge.objective`` accepts: the scorer's and the constrained ones built on them."""
    return [n for n, o in OBJECTIVES.items() if o.search or (o.constraint is not None and o.base in merge_objectives())]


def select_objectives() -> list[str]:
    """Names a stage can select its checkpoint on alone (``select_metric``, ``select_fallback``)."""
    return [n for n, o in OBJECTIVES.items() if o.constraint is None]


def add_constrained_values(rows: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Add every constrained objective's value to each row of ``rows`` (evaluator rows keyed
    ``initial``, ``refine``, ``merged``...) against ``rows["initial"]``; returns ``rows``."""
    initial = rows.get("initial")
    if initial is None:
        return rows
    for o in OBJECTIVES.values():
        if o.constraint is not None:
            for row in rows.values():
                if isinstance(row, dict) and o.base in row:
                    row[o.name] = o.value(row, initial)
    return rows
