"""Figures: depth error by ground-truth depth bin, and a merge-policy score heatmap.

matplotlib is imported, and switched to the Agg backend, inside each function, so
importing :mod:`u2rle` never touches a display or a backend.

Rows are either our metric dicts (keys ``depth_err_1m`` .. ``depth_err_10m``, see
:mod:`u2rle.metrics`) or paper rows shaped like ``paper_tables.json``
(``{"bins": [10 values], "iou2d": percent}``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from u2rle.merge import DEFAULT_DISTANCE_THRESHOLD_M, DEFAULT_U_THRESHOLD_M
from u2rle.metrics import N_DEPTH_BINS, depth_err_key

if TYPE_CHECKING:  # pragma: no cover
    from u2rle.merge import PolicySearchResult

__all__ = ["row_bins", "plot_depth_error", "plot_policy_heatmap"]


def row_bins(row: dict[str, Any]) -> np.ndarray:
    """The 10 per-bin mean depth errors (metres) of a metric dict or a paper row; ``nan`` if missing."""
    if "bins" in row:
        vals = [math.nan if v is None else float(v) for v in row["bins"]]
        if len(vals) != N_DEPTH_BINS:
            raise ValueError(f"a paper row needs {N_DEPTH_BINS} bins, got {len(vals)}")
        return np.asarray(vals)
    out = []
    for k in range(1, N_DEPTH_BINS + 1):
        v = row.get(depth_err_key(k))
        out.append(math.nan if v is None else float(v))
    return np.asarray(out)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_depth_error(
    rows: dict[str, dict[str, Any]],
    path: str | Path,
    paper_rows: dict[str, dict[str, Any]] | None = None,
    title: str = "Mean depth error by ground-truth depth",
) -> Path:
    """Mean depth error vs ground-truth depth bin (1..10 m), one line per row.

    Paper rows are drawn dashed and labelled "(paper)". Returns the written path.
    """
    plt = _pyplot()
    x = np.arange(1, N_DEPTH_BINS + 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, row in rows.items():
        ax.plot(x, row_bins(row), marker="o", label=name)
    for name, row in (paper_rows or {}).items():
        ax.plot(x, row_bins(row), linestyle="--", marker=".", alpha=0.8, label=f"{name} (paper)")
    ax.set_xticks(x)
    ax.set_xticklabels([str(k) if k < N_DEPTH_BINS else f"{k}+" for k in x])
    ax.set_xlabel("ground-truth depth bin (m): k holds k-1 <= d < k, 10 holds d >= 9")
    ax.set_ylabel("mean depth error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_policy_heatmap(result: PolicySearchResult, path: str | Path) -> Path:
    """Heatmap of a grid search's score table (uncertainty rows x distance columns).

    Marks the best cell (star) and, when inside the grid, the paper's policy (0.2 m, 5 m).
    """
    if result.table is None or result.u_grid is None or result.d_grid is None:
        raise ValueError("this search result has no table (not a grid search)")
    plt = _pyplot()
    table = np.asarray(result.table, dtype=np.float64)
    ug, dg = np.asarray(result.u_grid), np.asarray(result.d_grid)

    def edges(g: np.ndarray) -> np.ndarray:
        if len(g) == 1:
            return np.array([g[0] - 0.5, g[0] + 0.5])
        mid = 0.5 * (g[1:] + g[:-1])
        return np.concatenate([[g[0] - (mid[0] - g[0])], mid, [g[-1] + (g[-1] - mid[-1])]])

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    mesh = ax.pcolormesh(
        edges(dg),
        edges(ug),
        table,
        shading="flat",
        cmap="viridis" if result.higher_is_better else "viridis_r",
    )
    fig.colorbar(
        mesh,
        ax=ax,
        label=f"{result.objective} ({'higher' if result.higher_is_better else 'lower'} is better)",
    )
    ax.plot(
        result.policy.distance_threshold,
        result.policy.u_threshold,
        marker="*",
        color="red",
        markersize=14,
        linestyle="none",
        label=f"best {result.score:.4g}",
    )
    if ug[0] <= DEFAULT_U_THRESHOLD_M <= ug[-1] and dg[0] <= DEFAULT_DISTANCE_THRESHOLD_M <= dg[-1]:
        ax.plot(
            DEFAULT_DISTANCE_THRESHOLD_M,
            DEFAULT_U_THRESHOLD_M,
            marker="x",
            color="white",
            markersize=10,
            linestyle="none",
            label="paper (0.2 m, 5 m)",
        )
    ax.set_xlabel("distance threshold (m), initial-stage estimate")
    ax.set_ylabel("uncertainty threshold U (m)")
    ax.set_title(f"merge policy search ({result.policy.mode})")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
