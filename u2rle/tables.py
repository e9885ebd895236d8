"""Markdown tables in the paper's format, and the paper's own numbers when available.

The paper reports, per model, the mean depth error (metres) in each ground-truth depth
bin 1..10 m and the 2D IoU (%). :func:`paper_table` prints our rows in that format, with
the paper's rows beside them (labelled "(paper)"). The paper's published tables ship with
u2rle (``u2rle/data/paper_tables.json``, ``{table_name: {row_name: {"bins": [10 values],
"iou2d": percent}}}``); :func:`load_paper_tables` reads them, or a file of the same shape
named by a path or by the environment variable ``U2RLE_PAPER_TABLES``.
"""

from __future__ import annotations

import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from u2rle.metrics import N_DEPTH_BINS
from u2rle.plots import row_bins

__all__ = ["PAPER_TABLES_ENV", "PAPER_TABLES_RESOURCE", "paper_table", "metrics_table", "load_paper_tables"]

PAPER_TABLES_ENV = "U2RLE_PAPER_TABLES"
PAPER_TABLES_RESOURCE = ("u2rle.data", "paper_tables.json")  # (package, file) of the shipped tables


def _iou_percent(row: dict[str, Any]) -> float:
    """2D IoU in percent: paper rows are already percent, ours are fractions."""
    v = row.get("iou2d")
    if v is None:
        return math.nan
    return float(v) if "bins" in row else 100.0 * float(v)


def _fmt(v: float, digits: int, spread: float | None = None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    if spread is not None and math.isfinite(spread):
        return f"{v:.{digits}f} ± {spread:.{digits}f}"
    return f"{v:.{digits}f}"


def paper_table(
    rows: dict[str, dict[str, Any]],
    paper_rows: dict[str, dict[str, Any]] | None = None,
    spread: dict[str, dict[str, Any]] | None = None,
) -> str:
    """Markdown table: one line per row, columns ``1 .. 10`` (m) and ``2D IoU (%)``.

    Args:
        rows: ``{name: metric dict}`` (ours, from :mod:`u2rle.metrics`) or paper-shaped rows.
        paper_rows: ``{name: {"bins": [...], "iou2d": percent}}``, printed after ours
            with "(paper)" appended to the name.
        spread: ``{name: metric dict of standard deviations}`` (same keys as ``rows``);
            a row present here gets "mean ± std" cells (e.g. over seeds).
    """
    header = "| Model | " + " | ".join(str(k) for k in range(1, N_DEPTH_BINS + 1)) + " | 2D IoU (%) |"
    sep = "|---|" + "---:|" * (N_DEPTH_BINS + 1)
    lines = [header, sep]

    def line(name: str, row: dict[str, Any], std: dict[str, Any] | None) -> str:
        bins = row_bins(row)
        sbins = row_bins(std) if std is not None else [None] * N_DEPTH_BINS
        cells = [_fmt(v, 3, s) for v, s in zip(bins, sbins, strict=True)]
        cells.append(_fmt(_iou_percent(row), 2, None if std is None else _iou_percent(std)))
        return f"| {name} | " + " | ".join(cells) + " |"

    for name, row in rows.items():
        lines.append(line(name, row, (spread or {}).get(name)))
    for name, row in (paper_rows or {}).items():
        lines.append(line(f"{name} (paper)", row, None))
    return "\n".join(lines)


def metrics_table(rows: dict[str, dict[str, Any]], keys: list[str] | None = None, digits: int = 4) -> str:
    """Markdown table of any scalar metrics (default: the summary ones), one line per row."""
    keys = keys or [
        "depth_err_mean",
        "far_depth_err",
        "iou2d",
        "iou3d",
        "area_err_m2",
        "area_err_pct",
        "floor_px_err",
        "rmse",
        "delta1",
        "sigma_coverage",
        "sigma_nll",
        "merged_frac",
    ]
    lines = ["| Row | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, row in rows.items():
        cells = []
        for k in keys:
            v = row.get(k)
            cells.append(
                _fmt(float(v), digits) if isinstance(v, (int, float, np.floating, np.integer)) else "-"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def load_paper_tables(path: str | Path | None = None) -> dict[str, dict[str, Any]] | None:
    """The paper's tables: from ``path``, else ``$U2RLE_PAPER_TABLES``, else the shipped copy.

    A ``path`` (or environment variable) naming a missing file gives ``None``. Keys starting
    with ``_`` (comments such as ``_about``) are dropped. A file that is not a JSON object
    raises ``ValueError`` naming it.
    """
    if path is None:
        path = os.environ.get(PAPER_TABLES_ENV) or None
    if path is None:
        package, name = PAPER_TABLES_RESOURCE
        where = f"{package}/{name}"
        text = resources.files(package).joinpath(name).read_text(encoding="utf-8")
    else:
        where = Path(path).expanduser()
        if not where.is_file():
            return None
        text = where.read_text(encoding="utf-8")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object of tables")
    return {k: v for k, v in data.items() if not str(k).startswith("_")}
