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
=================== ======= ====== ===================================================

``search`` marks the objectives the vectorised merge-threshold search can score
(:class:`u2rle.merge.PolicyScorer`); the others can select checkpoints only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = ["Objective", "OBJECTIVES", "get_objective", "merge_objectives", "STAGE_DEFAULT_SELECT"]


@dataclass(frozen=True)
class Objective:
    """One selectable number: its direction, unit and what it is computed on."""

    name: str
    higher_is_better: bool
    unit: str
    description: str
    search: bool = False  # the merge-threshold search can score it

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
                  True),
        Objective("iou2d", True, "1", "mean per-panorama 2D IoU of the floor polygons on validation", True),
        Objective("iou3d", True, "1", "mean per-panorama 3D IoU on validation"),
        Objective("area_err_m2", False, "m^2", "mean absolute floor-area error on validation"),
        Objective("floor_px_err", False, "px", "mean floor-boundary error in pixels on validation"),
        Objective("loss", False, "1", "the stage's own loss on the validation split"),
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
    """Names the merge-threshold search can optimise."""
    return [n for n, o in OBJECTIVES.items() if o.search]
