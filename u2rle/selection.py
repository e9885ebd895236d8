"""Scoring a refinement stage by what it is for: the merged model's validation objective.

The refinement stage is trained to be merged into the initial stage's prediction, so its
best epoch is the one whose *merge* scores best on validation, not the one with the best
error of its own (which near walls dominate). :class:`MergedSelector` holds the initial
stage's cached validation predictions and, for each refinement epoch's validation
outputs, searches the merge thresholds exactly as the trial does afterwards
(:func:`u2rle.merge.search_policy`: a fixed threshold constrains the search of the
other, both fixed means no search) and returns the merged objective. Training uses it
to pick ``best.pt`` (:func:`u2rle.train.train`'s ``selector``), the sweep reports it per
refinement epoch as its one comparable metric (the fidelity of multi-fidelity search).

:func:`search_merge_policy` is the one threshold search every caller uses (the trial, the
selector, ``pipelines.merge_search``): a plain objective goes to
:func:`u2rle.merge.search_policy`; a constrained one (:mod:`u2rle.objectives`, e.g.
``far_depth_err_safe``) searches its base objective there, then marks infeasible cells and
falls back to the paper's policy or to merging nothing. :func:`resolve_selection` refuses
a checkpoint metric that is undefined on the validation data before training starts,
or names the fallback used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from u2rle.merge import (
    DEFAULT_DISTANCE_THRESHOLD_M,
    DEFAULT_U_THRESHOLD_M,
    SEARCH_MODES,
    MergePolicy,
    PolicyScorer,
    PolicySearchResult,
    best_cell,
    search_policy,
)
from u2rle.metrics import MAX_DEPTH_M, depth_bin_labels, evaluate_predictions
from u2rle.objectives import (
    Objective,
    add_constrained_values,
    get_objective,
    policy_objectives,
    select_objectives,
)
from u2rle.predictions import PredictionSet
from u2rle.scoring import FAR_DEPTH_M

__all__ = ["MergedSelector", "search_merge_policy", "policy_value", "resolve_selection", "SelectionUndefined"]


class SelectionUndefined(ValueError):
    """A selection objective has no value on the validation data (e.g. no wall beyond 5 m)."""


def policy_value(pset: PredictionSet, policy: MergePolicy, objective: str) -> float:
    """The objective of one policy on ``pset`` through the evaluator (constrained ones included)."""
    obj = get_objective(objective, "objective", allowed=policy_objectives())
    rows = add_constrained_values(evaluate_predictions(pset, policy))
    return obj.value(rows["merged"], rows["initial"])


def _bin_set(pset: PredictionSet, k: int) -> PredictionSet:
    """``pset`` whose valid columns are those of depth bin ``k``: its ``depth_err_mean`` is that bin's error."""
    return dataclasses.replace(pset, valid=pset.valid & (depth_bin_labels(pset.gt_depth_m) == k))


def search_merge_policy(
    pset: PredictionSet,
    objective: str = "depth_err_mean",
    u_grid: Sequence[float] | None = None,
    d_grid: Sequence[float] | None = None,
    mode: str = "u2rle",
    max_depth_m: float = MAX_DEPTH_M,
    fixed_u: float | None = None,
    fixed_d: float | None = None,
    heads: str = "floor",
    refine_weights: Sequence[float] | None = None,
) -> PolicySearchResult:
    """The merge-policy search for any ``merge.objective`` (arguments of :func:`u2rle.merge.search_policy`).

    A plain objective is :func:`u2rle.merge.search_policy`'s search. A constrained one
    (e.g. ``far_depth_err_safe``) searches its base objective on the same grids and fixed
    thresholds, then keeps the feasible cells only (:func:`_constrained`): the best
    feasible cell, else a safe fallback.

    ``refine_weights``: the blends searched (:class:`u2rle.merge.MergePolicy`
    ``refine_weight``; default ``(1.0,)``, the paper's switch). Each weight is searched as
    above and the best result over all of them is returned, ties to the larger weight;
    ``info["weights"]`` holds each weight's best score (and its fallback, if any).

    Raises:
        SelectionUndefined: a constrained objective's base has no column on ``pset`` (no far wall).
    """
    obj = get_objective(objective, "merge.objective", allowed=policy_objectives())
    weights = sorted({float(w) for w in ((1.0,) if refine_weights is None else refine_weights)}, reverse=True)
    if not weights:
        raise ValueError("refine_weights is empty")
    results = [_search_one_weight(pset, obj, u_grid, d_grid, mode, max_depth_m, fixed_u, fixed_d, heads, w)
               for w in weights]
    i = obj.best_index([r.score for r in results])  # first on ties: the larger weight
    best = results[0 if i is None else i]
    if len(weights) > 1:
        per_weight = {f"{w:g}": {"score": r.score, "fallback": r.info.get("fallback")}
                      for w, r in zip(weights, results, strict=True)}
        best = dataclasses.replace(best, info={**best.info, "weights": per_weight})
    return best


def _search_one_weight(pset: PredictionSet, obj: Objective, u_grid: Sequence[float] | None,
                       d_grid: Sequence[float] | None, mode: str, max_depth_m: float, fixed_u: float | None,
                       fixed_d: float | None, heads: str, refine_weight: float) -> PolicySearchResult:
    base = search_policy(pset, obj.base if obj.constraint is not None else obj.name, u_grid, d_grid, mode=mode,
                         max_depth_m=max_depth_m, fixed_u=fixed_u, fixed_d=fixed_d, heads=heads,
                         refine_weight=refine_weight)
    if obj.constraint is None:
        return base
    if base.info.get("n_columns", 0) == 0:
        raise SelectionUndefined(f"merge.objective {obj.name}: {obj.base} is undefined on these validation "
                                 f"predictions (no column with ground truth >= {FAR_DEPTH_M:g} m)")
    return _constrained(pset, obj, base, mode, max_depth_m, heads)


def _constrained(pset: PredictionSet, obj: Objective, base: PolicySearchResult, mode: str, max_depth_m: float,
                 heads: str) -> PolicySearchResult:
    """``base`` (the base objective's search) restricted to the cells ``obj``'s constraint allows.

    Each constrained bin's merged error comes from a :class:`u2rle.merge.PolicyScorer` on
    that bin's columns. Infeasible cells are NaN in ``table`` (never chosen; blank in the
    heatmap) and ``info["feasible"]`` holds the mask. Among the cells the fixed thresholds
    allow, the best feasible one is chosen; when none is, the better of the paper's
    0.2 m / 5 m and merging nothing (``mode="initial"``, always feasible), recorded as
    ``info["fallback"]``.
    """
    objective = obj.name
    feasible = np.ones(base.table.shape, dtype=bool)
    near: dict[str, Any] = {}
    # the baselines' feasibility: never merge, always merge, the paper's policy (as PolicyScorer.baselines)
    corners = {"initial": (math.inf, math.inf), "refine": (-math.inf, -math.inf),
               "paper_default": (DEFAULT_U_THRESHOLD_M, DEFAULT_DISTANCE_THRESHOLD_M)}
    corner_ok = dict.fromkeys(corners, True)
    w = base.policy.refine_weight
    for k in obj.constraint.bins:
        scorer = PolicyScorer(_bin_set(pset, k), "depth_err_mean", mode, max_depth_m=max_depth_m, refine_weight=w)
        if scorer.n_columns == 0:
            continue
        init_err = scorer.baselines()["initial"]
        feasible &= obj.constraint.bin_feasible(scorer.table(base.u_grid, base.d_grid), init_err)
        for name, (u, d) in corners.items():
            corner_ok[name] &= bool(obj.constraint.bin_feasible(scorer.table([u], [d])[0, 0], init_err))
        near[str(k)] = {"initial": init_err, "n_columns": scorer.n_columns}
    table = np.where(feasible & np.isfinite(base.table), base.table, np.nan)
    allowed = np.ones(table.shape, dtype=bool)
    if base.fixed["u_threshold"] is not None:
        allowed &= (base.u_grid == base.fixed["u_threshold"])[:, None]
    if base.fixed["distance_threshold"] is not None:
        allowed &= (base.d_grid == base.fixed["distance_threshold"])[None, :]
    fallback = None
    if np.isfinite(table[allowed]).any():
        j, k = best_cell(table, obj.higher_is_better, allowed)
        policy, score = MergePolicy(float(base.u_grid[j]), float(base.d_grid[k]), mode=mode, heads=heads,
                                    refine_weight=w), float(table[j, k])
    else:
        candidates = [("paper", MergePolicy(DEFAULT_U_THRESHOLD_M, DEFAULT_DISTANCE_THRESHOLD_M, heads=heads)),
                      ("merge nothing", MergePolicy(mode="initial", heads=heads))]
        scored = [(name, pol, policy_value(pset, pol, objective)) for name, pol in candidates]
        i = obj.best_index([v for _, _, v in scored])
        fallback, policy, score = scored[0 if i is None else i]
    baselines = {name: base.baselines[name] if ok else math.inf for name, ok in corner_ok.items()}
    info = {**base.info, "base_objective": obj.base, "constraint": obj.rule(), "near_bins": near,
            "rel_tol": obj.constraint.rel_tol, "feasible": feasible, "n_feasible": int(feasible.sum()),
            "fallback": fallback}
    return PolicySearchResult(policy=policy, score=float(score), table=table, u_grid=base.u_grid,
                              d_grid=base.d_grid, objective=objective, higher_is_better=obj.higher_is_better,
                              baselines=baselines, info=info, fixed=dict(base.fixed))


def _has_far_column(samples: Sequence[Any], width: int, far_depth_m: float = FAR_DEPTH_M) -> bool:
    for s in samples:
        depth = np.asarray(s.columns(width)[2], dtype=np.float64)
        if np.any(np.isfinite(depth) & (depth >= far_depth_m)):
            return True
    return False


def resolve_selection(
    objective: Objective,
    val_samples: Sequence[Any],
    width: int,
    fallback: str | None,
    where: str = "validation data",
) -> dict[str, Any] | None:
    """Check that ``objective`` is defined on ``val_samples``, before training starts.

    Returns ``None`` when it is (or there is no validation split: the last epoch is kept);
    otherwise ``{"metric": fallback, "requested": name, "fallback_reason": ...}`` when a
    ``fallback`` (a :func:`u2rle.objectives.select_objectives` name) is configured.

    Raises:
        SelectionUndefined: undefined and no fallback configured (or the fallback is
            undefined as well).
    """
    if not len(val_samples) or objective.defined_on != "far" or _has_far_column(val_samples, width):
        return None
    reason = (f"{objective.name} is undefined on {where}: none of its {len(val_samples)} panoramas has a wall "
              f"column at >= {FAR_DEPTH_M:g} m")
    if fallback is None:
        raise SelectionUndefined(f"select_metric: {reason}; refusing to train (best.pt would silently be the last "
                                 "epoch): add far rooms to val_data or set select_fallback (e.g. depth_err_mean)")
    fb = get_objective(fallback, "select_fallback", allowed=select_objectives())
    if fb.defined_on == "far":
        raise SelectionUndefined(f"select_fallback {fallback} is undefined too: {reason}")
    return {"metric": fb.name, "requested": objective.name, "fallback_reason": reason}


class MergedSelector:
    """Merged validation objective of refinement outputs against fixed initial outputs.

    Args:
        initial: the initial stage's validation predictions (with ground truth); the
            refinement outputs scored later must be of the same panoramas, in order.
        objective: a merge objective name (:func:`u2rle.objectives.merge_objectives`).
        mode, u_grid, d_grid, fixed_u, fixed_d: as :func:`u2rle.merge.search_policy`;
            modes ``"initial"`` / ``"refine"`` score that fixed policy.
        refine_weights: the blends searched (:func:`search_merge_policy`; ``None``: the paper's switch).
        initial_key: what identifies the initial stage (recorded, and part of the
            refinement stage's cache key: its ``best.pt`` depends on it).
    """

    def __init__(
        self,
        initial: PredictionSet,
        objective: str,
        mode: str = "u2rle",
        u_grid: Sequence[float] | None = None,
        d_grid: Sequence[float] | None = None,
        fixed_u: float | None = None,
        fixed_d: float | None = None,
        initial_key: str | None = None,
        refine_weights: Sequence[float] | None = None,
    ) -> None:
        self.objective: Objective = get_objective(objective, "merge.objective", allowed=policy_objectives())
        self.initial = initial
        self.mode = mode
        self.u_grid = None if u_grid is None else [float(x) for x in u_grid]
        self.d_grid = None if d_grid is None else [float(x) for x in d_grid]
        self.fixed_u, self.fixed_d = fixed_u, fixed_d
        self.initial_key = initial_key
        self.refine_weights = None if refine_weights is None else [float(x) for x in refine_weights]
        self.last_search = None

    def describe(self) -> dict[str, Any]:
        """What the score means (JSON; also the extra identity of the stage it selects)."""
        return {
            "on": "merged validation objective",
            "objective": self.objective.name,
            "mode": self.mode,
            "u_grid": self.u_grid,
            "d_grid": self.d_grid,
            "fixed": {"u_threshold": self.fixed_u, "distance_threshold": self.fixed_d},
            **({} if self.refine_weights is None else {"refine_weights": self.refine_weights}),
            "initial_key": self.initial_key,
            "n_val": len(self.initial),
        }

    def with_refinement(self, outputs: dict[str, np.ndarray]) -> PredictionSet:
        """The initial predictions with ``outputs`` (``{head: (N, W)}``) as refinement."""
        n, w = self.initial.init_floor_lat.shape
        if outputs["floor"].shape != (n, w):
            raise ValueError(f"refinement outputs {outputs['floor'].shape} do not match the initial stage's "
                             f"validation predictions {(n, w)}: both stages must see the same validation split")
        return dataclasses.replace(self.initial, ref_floor_lat=outputs["floor"], ref_ceil_lat=outputs["ceil"],
                                   ref_depth_m=outputs["depth"])

    def __call__(self, outputs: dict[str, np.ndarray]) -> dict[str, float]:
        """``{"score", "u_threshold", "distance_threshold", "merged_frac"}`` for one epoch."""
        pset = self.with_refinement(outputs)
        if self.mode in SEARCH_MODES:
            res = search_merge_policy(pset, self.objective.name, self.u_grid, self.d_grid, mode=self.mode,
                                      fixed_u=self.fixed_u, fixed_d=self.fixed_d,
                                      refine_weights=self.refine_weights)
            self.last_search = res
            policy, score = res.policy, res.score
        else:
            policy = MergePolicy(mode=self.mode)
            score = policy_value(pset, policy, self.objective.name)
        mask = policy.merge_mask(pset.init_floor_lat, pset.init_sigma_lat, pset.camera_height_m)
        return {"score": float(score), "u_threshold": policy.u_threshold,
                "distance_threshold": policy.distance_threshold, "refine_weight": policy.refine_weight,
                "merged_frac": float(mask.mean())}
