"""Benchmark: merge-policy search throughput on a synthetic 1000-panorama W=1024 set.

Usage::

    python benchmarks/bench_merge.py --out runs/bench_merge.json
    python benchmarks/bench_merge.py --n 200 --width 512 --repeats 3 --out /tmp/bench.json   # quicker

Times :func:`u2rle.merge.search_policy` end to end (per-column precomputation + the whole
score table) for the depth-error objective and the 2D IoU objective, median of
``--repeats`` runs after one warm-up, and writes JSON records
``{"name", "value", "unit", "config"}``: ``merge_search_policies_per_s`` and
``merge_search_iou_policies_per_s`` (grid cells scored per second). The table-only rate
(precomputation excluded, i.e. re-scoring another grid) is in each record's config.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from common import record

from u2rle.merge import DEFAULT_D_GRID, DEFAULT_U_GRID, PolicyScorer, search_policy
from u2rle.predictions import synthetic_prediction_set


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="panoramas in the synthetic set")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_merge.json"))
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    pset = synthetic_prediction_set(n=args.n, width=args.width, seed=args.seed)
    build_s = time.perf_counter() - t0
    ug, dg = DEFAULT_U_GRID, DEFAULT_D_GRID
    n_policies = len(ug) * len(dg)
    records = []
    for objective, name in (
        ("depth_err_mean", "merge_search_policies_per_s"),
        ("iou2d", "merge_search_iou_policies_per_s"),
    ):
        total_s = _median_time(lambda obj=objective: search_policy(pset, obj, ug, dg), args.repeats)
        scorer = PolicyScorer(pset, objective)
        table_s = _median_time(lambda sc=scorer: sc.table(ug, dg), args.repeats)
        result = search_policy(pset, objective, ug, dg)
        config = {
            "objective": objective,
            "n_panoramas": args.n,
            "width": args.width,
            "n_policies": n_policies,
            "u_grid": [float(ug[0]), float(ug[-1]), len(ug)],
            "d_grid": [float(dg[0]), float(dg[-1]), len(dg)],
            "repeats": args.repeats,
            "median_search_s": round(total_s, 4),
            "median_table_only_s": round(table_s, 4),
            "table_only_policies_per_s": round(n_policies / table_s, 1),
            "includes_precompute": True,
            "best_policy": result.policy.to_dict(),
            "best_score": result.score,
            "synthetic_set_build_s": round(build_s, 3),
            "cpu_count": os.cpu_count(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
        }
        rec = record(name, round(n_policies / total_s, 1), "policies/s", config)  # with env: commit, CPU, load
        records.append(rec)
        print(
            f"{name}: {rec['value']:.1f} policies/s ({n_policies} policies in {total_s:.3f} s end to end; "
            f"table only {config['table_only_policies_per_s']:.1f} policies/s)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(records, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
