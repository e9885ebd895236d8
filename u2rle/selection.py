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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from u2rle.merge import SEARCH_MODES, MergePolicy, search_policy
from u2rle.metrics import evaluate_predictions
from u2rle.objectives import Objective, get_objective, merge_objectives
from u2rle.predictions import PredictionSet

__all__ = ["MergedSelector"]


class MergedSelector:
    """Merged validation objective of refinement outputs against fixed initial outputs.

    Args:
        initial: the initial stage's validation predictions (with ground truth); the
            refinement outputs scored later must be of the same panoramas, in order.
        objective: a merge objective name (:func:`u2rle.objectives.merge_objectives`).
        mode, u_grid, d_grid, fixed_u, fixed_d: as :func:`u2rle.merge.search_policy`;
            modes ``"initial"`` / ``"refine"`` score that fixed policy.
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
    ) -> None:
        self.objective: Objective = get_objective(objective, "merge.objective", allowed=merge_objectives())
        self.initial = initial
        self.mode = mode
        self.u_grid = None if u_grid is None else [float(x) for x in u_grid]
        self.d_grid = None if d_grid is None else [float(x) for x in d_grid]
        self.fixed_u, self.fixed_d = fixed_u, fixed_d
        self.initial_key = initial_key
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
            res = search_policy(pset, self.objective.name, self.u_grid, self.d_grid, mode=self.mode,
                                fixed_u=self.fixed_u, fixed_d=self.fixed_d)
            self.last_search = res
            policy, score = res.policy, res.score
        else:
            policy = MergePolicy(mode=self.mode)
            score = evaluate_predictions(pset, policy)["merged"][self.objective.name]
        mask = policy.merge_mask(pset.init_floor_lat, pset.init_sigma_lat, pset.camera_height_m)
        return {"score": float(score), "u_threshold": policy.u_threshold,
                "distance_threshold": policy.distance_threshold, "merged_frac": float(mask.mean())}
