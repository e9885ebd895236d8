"""Figures: depth error by ground-truth depth bin, a merge-policy score heatmap, the layout
overlay on the panorama at its own resolution, and the sigma's calibration (reliability) plot.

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

__all__ = ["row_bins", "plot_depth_error", "plot_policy_heatmap", "overlay_width", "draw_layout_overlay",
           "plot_calibration"]

OVERLAY_MIN_WIDTH = 1024  # an overlay is drawn at the panorama's width, and at least this wide (pixels)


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


# --------------------------------------------------------------------------------------
# The layout on the panorama
# --------------------------------------------------------------------------------------
def overlay_width(image_width: int, min_width: int = OVERLAY_MIN_WIDTH) -> int:
    """The overlay's width: the panorama's own, or ``min_width`` for a smaller one (even)."""
    return int(max(image_width, min_width) // 2 * 2)


def _at_columns(values: np.ndarray, out_width: int) -> np.ndarray:
    """Per-column ``(W,)`` values resampled to ``out_width`` columns, linearly and wrapping round.

    Output column ``x`` looks along the model's continuous column ``(x + 0.5) W / out_width - 0.5``
    (both centre based, :mod:`u2rle.geometry`).
    """
    v = np.asarray(values, np.float64)
    w = len(v)
    c = (np.arange(out_width) + 0.5) * w / out_width - 0.5
    return np.interp(c, np.arange(-1, w + 1), np.concatenate([v[-1:], v, v[:1]]))


def draw_layout_overlay(image: np.ndarray, floor_lat: np.ndarray, ceil_lat: np.ndarray,
                        merged: np.ndarray | None = None, uncertain: np.ndarray | None = None,
                        corners: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
                        floor_band: tuple[np.ndarray, np.ndarray] | None = None,
                        min_width: int = OVERLAY_MIN_WIDTH) -> np.ndarray:
    """The predicted layout drawn on the panorama at its own resolution (at least ``min_width``).

    Args:
        image: uint8 RGB panorama ``(H, 2H, 3)`` of any size (the input image, not the
            model-width one); a smaller one is upscaled to ``min_width``.
        floor_lat / ceil_lat: ``(W,)`` per-column boundaries at the model width (radians).
        merged: ``(W,)`` bool, columns taken from the refinement stage: orange marks under the
            horizon.
        uncertain: ``(W,)`` bool, columns whose uncertainty exceeds the policy's threshold: red marks.
        corners: the floor plan's corners ``(columns (K,) continuous at the model width,
            floor latitudes (K,), ceiling latitudes (K,) or None)``: white discs joined by a wall edge.
        floor_band: ``(lower, upper)`` floor latitudes ``(W,)`` of the ± 1 sigma band, drawn thin.

    Returns:
        uint8 RGB ``(H', 2H', 3)``, ``H' = overlay_width(2H, min_width) / 2``.
    """
    import cv2

    w_out = overlay_width(image.shape[1], min_width)
    h_out = w_out // 2
    img = image if image.shape[1] == w_out else cv2.resize(image, (w_out, h_out), interpolation=cv2.INTER_LINEAR)
    img = np.ascontiguousarray(img).copy()
    w = len(floor_lat)
    thick = max(1, int(round(w_out / 1024)))
    xs = np.arange(w_out)
    from u2rle import geometry

    def polyline(lat: np.ndarray, colour: tuple[int, int, int], width: int) -> None:
        rows = geometry.lat_to_row(_at_columns(lat, w_out), h_out)
        ok = np.isfinite(rows)
        pts = np.stack([xs, np.clip(np.where(ok, rows, 0), 0, h_out - 1)], 1)
        breaks = np.flatnonzero(np.abs(np.diff(rows)) > h_out / 4) + 1  # a jump of a quarter height: a gap
        for seg in np.split(np.arange(w_out), breaks):
            seg = seg[ok[seg]]
            if len(seg) > 1:
                cv2.polylines(img, [np.round(pts[seg] * 16).astype(np.int32)], False, colour, width, cv2.LINE_AA,
                              shift=4)

    if floor_band is not None:
        for lat in floor_band:
            polyline(lat, (170, 255, 170), max(1, thick // 2))
    polyline(np.asarray(floor_lat, np.float64), (40, 255, 40), thick)
    polyline(np.asarray(ceil_lat, np.float64), (60, 160, 255), thick)
    model_col = np.clip(np.floor((xs + 0.5) * w / w_out).astype(int), 0, w - 1)  # the model column under x
    mark = max(3, h_out // 170)
    horizon = h_out // 2
    if uncertain is not None:
        img[horizon - 2 * mark : horizon - mark][:, np.asarray(uncertain, bool)[model_col]] = (255, 40, 40)
    if merged is not None:
        img[horizon - mark : horizon][:, np.asarray(merged, bool)[model_col]] = (255, 160, 0)
    if corners is not None:
        cols, f_lat, c_lat = corners
        x = (np.asarray(cols, np.float64) + 0.5) * w_out / w - 0.5
        yf = geometry.lat_to_row(np.asarray(f_lat, np.float64), h_out)
        yc = geometry.lat_to_row(np.asarray(c_lat, np.float64), h_out) if c_lat is not None else None
        for i in range(len(x)):
            pf = (int(round(x[i])), int(round(np.clip(yf[i], 0, h_out - 1))))
            if yc is not None and np.isfinite(yc[i]):
                pc = (pf[0], int(round(np.clip(yc[i], 0, h_out - 1))))
                cv2.line(img, pc, pf, (255, 255, 255), thick, cv2.LINE_AA)
                cv2.circle(img, pc, 3 * thick, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(img, pf, 3 * thick + 1, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(img, pf, 3 * thick, (255, 255, 255), -1, cv2.LINE_AA)
    return img


# --------------------------------------------------------------------------------------
# Calibration of the sigma
# --------------------------------------------------------------------------------------
def plot_calibration(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
                     title: str = "floor-boundary sigma: coverage on validation") -> Path:
    """Observed against nominal coverage of the ``k``-sigma intervals, one line per curve.

    ``curves``: ``{label: (nominal (M,), observed (M,))}`` (:func:`u2rle.calibration.coverage_curve`);
    labels ``"ROOMS, raw"`` and ``"ROOMS, <scale>"`` share a colour (raw solid, rescaled dashed).
    The diagonal is a calibrated sigma, below it an over-confident one.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 5.0))
    ax.plot([0, 100], [0, 100], color="grey", lw=1, ls=":", label="calibrated (nominal = observed)")
    colours: dict[str, str] = {}
    for label, (nominal, observed) in curves.items():
        rooms, _, kind = label.rpartition(", ")  # "ROOMS, raw" solid; "ROOMS, x1.3" dashed, same colour
        colour = colours.setdefault(rooms or label, f"C{len(colours)}")
        ax.plot(100 * np.asarray(nominal), 100 * np.asarray(observed), marker=".", ms=3, color=colour,
                ls="-" if kind in ("raw", "") else "--", label=label)
    for q in (68.27, 95.45):
        ax.axvline(q, color="grey", lw=0.5, alpha=0.5)
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 100)
    ax.set_xlabel("nominal coverage of +- k sigma (%)")
    ax.set_ylabel("observed share of columns within +- k sigma (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
