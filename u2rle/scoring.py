"""Array rules shared by the metrics and the merge, so that neither imports the other.

:mod:`u2rle.metrics` scores predictions and :mod:`u2rle.merge` chooses, per column, which
stage's boundary to keep. Both must see a prediction the same way; these are the rules
they share (pure numpy and shapely, float64):

* Depth limits (metres): predicted depths are clipped to ``[MIN_DEPTH_M, MAX_DEPTH_M]``
  and a non-finite one (a boundary at or past the horizon) is set to the upper bound
  (:func:`clip_depth`); ``FAR_DEPTH_M`` is where "far" walls begin (the paper's 5 m).
* Which ground-truth columns count (:func:`valid_columns`).
* A camera height given per sample against a batch of columns
  (:func:`camera_height_like`).
* Polygon vertices as a shapely geometry, repaired when invalid (:func:`to_geometry`).
"""

from __future__ import annotations

import numpy as np
import shapely

__all__ = [
    "MAX_DEPTH_M",
    "MIN_DEPTH_M",
    "FAR_DEPTH_M",
    "clip_depth",
    "camera_height_like",
    "valid_columns",
    "to_geometry",
]

MAX_DEPTH_M = 50.0  # predicted depths are clipped here; non-finite ones are set to it
MIN_DEPTH_M = 1e-3  # lower clip of predicted depths (a boundary at the nadir)
FAR_DEPTH_M = 5.0  # "far" columns: ground-truth depth >= 5 m (the paper's merge distance)


def clip_depth(depth_m: np.ndarray, max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """Predicted depths clipped to ``[MIN_DEPTH_M, max_depth_m]``; ``inf``/``NaN`` -> ``max_depth_m``."""
    d = np.asarray(depth_m, dtype=np.float64)
    return np.where(np.isfinite(d), np.clip(d, MIN_DEPTH_M, max_depth_m), max_depth_m)


def camera_height_like(camera_height_m: float | np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Camera height broadcast against ``lat``: a scalar, or ``(B,)`` against ``(B, W)`` -> ``(B, 1)``.

    Raises:
        ValueError: ``(B,)`` heights for a batch of a different size.
    """
    h = np.asarray(camera_height_m, dtype=np.float64)
    if h.ndim == 1 and lat.ndim == 2:
        if len(h) != lat.shape[0]:
            raise ValueError(f"camera_height_m has {len(h)} entries for a batch of {lat.shape[0]}")
        h = h[:, None]
    return h


def valid_columns(gt_depth_m: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """Columns that are scored: finite, non-negative ground-truth depth and ``valid`` (if given).

    Boolean array of ``gt_depth_m``'s shape.
    """
    gt = np.asarray(gt_depth_m, dtype=np.float64)
    ok = np.isfinite(gt) & (gt >= 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    return ok


def _polygonal(geom: shapely.Geometry) -> shapely.Geometry:
    """The polygonal parts of a geometry (a Polygon / MultiPolygon, possibly empty)."""
    parts = [g for g in shapely.get_parts(geom) if g.geom_type in ("Polygon", "MultiPolygon")]
    if not parts:
        return shapely.Polygon()
    return shapely.union_all(parts) if len(parts) > 1 else parts[0]


def to_geometry(polygon: np.ndarray) -> tuple[shapely.Geometry | None, str]:
    """``(N, 2)`` vertices -> (shapely polygon, status).

    Status ``ok`` (valid as given), ``repaired`` (``shapely.make_valid``, polygonal parts
    kept) or the failure (geometry ``None``): ``bad_shape``, ``nonfinite_vertices``,
    ``too_few_vertices``, ``unrepairable``.
    """
    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        return None, "bad_shape"
    if not np.all(np.isfinite(p)):
        return None, "nonfinite_vertices"
    if len(p) < 3:
        return None, "too_few_vertices"
    geom = shapely.Polygon(p)
    if geom.is_valid and geom.area > 0:
        return geom, "ok"
    fixed = _polygonal(shapely.make_valid(geom))
    if fixed.is_empty or fixed.area <= 0:
        return None, "unrepairable"
    return fixed, "repaired"
