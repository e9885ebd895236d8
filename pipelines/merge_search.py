"""Search the merge thresholds on cached predictions: a grid (exact table) or Optuna TPE.

Usage::

    # grid search, writes result JSON + heatmap
    python -m pipelines.merge_search --predictions runs/val_predictions.npz \
        --objective depth_err_mean --method grid --out runs/merge_search
    # Optuna TPE over continuous thresholds (same scorer, seeded)
    python -m pipelines.merge_search --predictions runs/val_predictions.npz \
        --objective iou2d --method optuna --n-trials 200 --seed 0 --out runs/merge_search
    # smoke test on a small synthetic set (seconds, CPU)
    python -m pipelines.merge_search --smoke-test --out /tmp/merge_search
    # the safe objective: best far-wall error with no 0-4 m bin worse than the initial stage
    python -m pipelines.merge_search --predictions runs/val_predictions.npz \
        --objective far_depth_err_safe --method grid --out runs/merge_search

Both methods score with :class:`u2rle.merge.PolicyScorer`, so a grid cell and an Optuna
trial at the same thresholds give the same number. Optuna lives here, not in ``u2rle/``.
The grid method goes through :func:`u2rle.selection.search_merge_policy` (the trial's search),
so constrained objectives (``far_depth_err_safe``) mark infeasible cells and fall back
safely; Optuna searches the scorer's plain objectives only.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from u2rle.merge import (
    DEFAULT_D_GRID,
    DEFAULT_U_GRID,
    DEFAULT_W_GRID,
    SEARCH_MODES,
    MergePolicy,
    PolicyScorer,
    PolicySearchResult,
)
from u2rle.metrics import MAX_DEPTH_M
from u2rle.objectives import merge_objectives, policy_objectives
from u2rle.predictions import PredictionSet, synthetic_prediction_set
from u2rle.selection import search_merge_policy

__all__ = ["optuna_search_policy", "main"]


def optuna_search_policy(
    pset: PredictionSet,
    objective: str = "depth_err_mean",
    n_trials: int = 100,
    seed: int = 0,
    mode: str = "u2rle",
    u_range: tuple[float, float] = (float(DEFAULT_U_GRID[0]), float(DEFAULT_U_GRID[-1])),
    d_range: tuple[float, float] = (float(DEFAULT_D_GRID[0]), float(DEFAULT_D_GRID[-1])),
    max_depth_m: float = MAX_DEPTH_M,
) -> PolicySearchResult:
    """Optuna TPE over continuous thresholds (metres), seeded and sequential (deterministic).

    Mode ``"distance"`` searches only the distance threshold and ``"uncertainty"`` only
    the uncertainty threshold. Returns a :class:`PolicySearchResult` with ``table=None``
    and every trial as ``(u_threshold, distance_threshold, score)``.
    """
    import optuna

    scorer = PolicyScorer(pset, objective, mode, max_depth_m=max_depth_m)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=seed)
    study = optuna.create_study(
        direction="maximize" if scorer.higher_is_better else "minimize", sampler=sampler
    )

    def trial_fn(trial: optuna.Trial) -> float:
        u = trial.suggest_float("u_threshold", *u_range) if mode != "distance" else 0.0
        d = trial.suggest_float("distance_threshold", *d_range) if mode != "uncertainty" else 0.0
        score = scorer.score(u, d)
        return score if math.isfinite(score) else (-math.inf if scorer.higher_is_better else math.inf)

    study.optimize(trial_fn, n_trials=n_trials, n_jobs=1, show_progress_bar=False)
    trials = tuple(
        (t.params.get("u_threshold", 0.0), t.params.get("distance_threshold", 0.0), float(t.value))
        for t in study.trials
        if t.value is not None
    )
    best = study.best_trial
    policy = MergePolicy(
        u_threshold=best.params.get("u_threshold", 0.0),
        distance_threshold=best.params.get("distance_threshold", 0.0),
        mode=mode,
    )
    return PolicySearchResult(
        policy=policy,
        score=float(best.value),
        table=None,
        u_grid=None,
        d_grid=None,
        objective=objective,
        higher_is_better=scorer.higher_is_better,
        method="optuna-tpe",
        baselines=scorer.baselines(),
        trials=trials,
        info={
            "n_samples": scorer.n_samples,
            "n_columns": scorer.n_columns,
            "n_trials": n_trials,
            "seed": seed,
            "u_range": list(u_range),
            "d_range": list(d_range),
            "max_depth_m": max_depth_m,
        },
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", type=Path, help="PredictionSet .npz (see u2rle.predictions)")
    ap.add_argument("--objective", choices=policy_objectives(), default="depth_err_mean")
    ap.add_argument("--method", choices=("grid", "optuna"), default="grid")
    ap.add_argument("--mode", choices=SEARCH_MODES, default="u2rle")
    ap.add_argument("--refine-weights", default="1",
                    help="comma-separated blend weights searched with the thresholds (grid method; 1: the paper's "
                    "switch, 'all': 0, 0.1, ..., 1)")
    ap.add_argument("--n-trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/merge_search"))
    ap.add_argument(
        "--smoke-test", action="store_true", help="a small synthetic set instead of --predictions"
    )
    args = ap.parse_args(argv)

    if args.smoke_test:
        pset = synthetic_prediction_set(n=20, width=256, seed=args.seed)
        args.n_trials = min(args.n_trials, 10)
    elif args.predictions is None:
        ap.error("--predictions is required (or --smoke-test)")
    else:
        pset = PredictionSet.load(args.predictions)

    if args.method == "optuna" and args.objective not in merge_objectives():
        ap.error(f"--method optuna searches {', '.join(merge_objectives())}; use --method grid for {args.objective}")
    try:
        weights = DEFAULT_W_GRID.tolist() if args.refine_weights == "all" else [
            float(w) for w in args.refine_weights.split(",")]
    except ValueError:
        ap.error(f"--refine-weights: numbers in [0, 1] separated by commas, or 'all'; got {args.refine_weights!r}")
    if any(not 0.0 <= w <= 1.0 for w in weights):
        ap.error(f"--refine-weights must be in [0, 1], got {args.refine_weights!r}")
    if args.method == "optuna" and weights != [1.0]:
        ap.error("--refine-weights is searched by --method grid only")
    if args.method == "grid":
        result = search_merge_policy(pset, args.objective, mode=args.mode, refine_weights=weights)
    else:
        result = optuna_search_policy(
            pset, args.objective, n_trials=args.n_trials, seed=args.seed, mode=args.mode
        )
    result.info["fingerprint"] = pset.fingerprint
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"{args.method}_{args.mode}_{args.objective}"
    path = result.save(args.out / f"{stem}.json")
    if result.table is not None:
        from u2rle.plots import plot_policy_heatmap

        plot_policy_heatmap(result, args.out / f"{stem}.png")
    summary = {
        "policy": result.policy.to_dict(),
        "score": result.score,
        "baselines": result.baselines,
        "result": str(path),
    }
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
