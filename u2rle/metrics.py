"""Layout metrics: pure functions behind one evaluator (``reset / process / evaluate``).

Depth error by ground-truth depth bin (the paper's main table)
    The per-column error is ``|d_pred - d_gt|`` with both depths the horizontal wall
    distance of the floor boundary projected to the top-down view (metres). Bins are
    labelled ``1..10``: label ``k`` holds ground-truth depths ``k - 1 <= d_gt < k`` for
    ``k = 1..9`` and label ``10`` holds ``d_gt >= 9`` (open-ended, so distant walls are
    never dropped). A bin's error is pooled: the sum of its columns' errors over their
    count, across all samples. Columns with a non-finite or negative ground-truth depth
    (or ``valid == False``) are left out.
Non-finite predictions
    A predicted boundary at or past the horizon has an infinite depth; every predicted
    depth is clipped to ``[MIN_DEPTH_M, max_depth_m]`` (default ``MAX_DEPTH_M = 50`` m)
    and a non-finite one (``inf`` or ``NaN``) is set to ``max_depth_m``, so errors are
    large but finite, never ``NaN``. The predicted floor polygon is built from these
    clipped depths. Clipped columns are counted (``notes["pred_depth_clipped"]``).
2D IoU
    Predicted polygon = the per-column boundary points (one vertex per column, no
    post-processing). An invalid (e.g. self-intersecting) polygon is repaired with
    ``shapely.make_valid`` keeping its polygonal parts; if nothing polygonal is left the
    sample scores 0 and the reason is counted in ``failed``.
3D IoU
    Prisms standing on the same floor: intersection = floor intersection x the lower
    height. The predicted ceiling height is the median over columns of
    ``h_cam + d_floor * tan(ceil_lat)`` (see :func:`estimate_ceiling_height_m`).
RMSE and delta_1
    As HorizonNet / LGT-Net report them, but on the per-column horizontal depth of the
    floor boundary: per sample ``sqrt(mean((d_pred - d_gt)^2))`` and the fraction of
    columns with ``max(d_pred / d_gt, d_gt / d_pred) < 1.25``, averaged over samples.

Flat metric names (for trackers), always all present (``nan`` where not applicable):
``depth_err_1m .. depth_err_10m``, ``depth_count_1m .. depth_count_10m``,
``depth_err_mean`` (pooled over all valid columns), ``far_depth_err`` (pooled over
ground-truth depth ``>= FAR_DEPTH_M`` = 5 m), ``iou2d``, ``iou3d`` (fractions),
``area_err_m2``, ``area_err_pct``, ``floor_px_err``, ``sigma_coverage``, ``sigma_nll``,
``rmse``, ``delta1``, ``depth_head_err_mean``, ``merged_frac``, ``n_samples``,
``n_columns``; plus ``failed`` and ``notes`` (``{reason: count}``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from u2rle import geometry
from u2rle.scoring import FAR_DEPTH_M, MAX_DEPTH_M, MIN_DEPTH_M, clip_depth
from u2rle.scoring import camera_height_like as _height_like
from u2rle.scoring import to_geometry as _to_geometry
from u2rle.scoring import valid_columns as _valid_columns

if TYPE_CHECKING:  # pragma: no cover
    from u2rle.merge import MergePolicy
    from u2rle.predictions import PredictionSet

__all__ = [
    "N_DEPTH_BINS",
    "MAX_DEPTH_M",
    "MIN_DEPTH_M",
    "FAR_DEPTH_M",
    "DELTA1_THRESHOLD",
    "SIGMA_COVERAGE_IDEAL",
    "depth_bin_labels",
    "clip_depth",
    "floor_depth_m",
    "depth_error_by_bin",
    "star_polygon",
    "polygon_iou",
    "iou_2d",
    "iou_3d",
    "estimate_ceiling_height_m",
    "area_error",
    "floor_pixel_error",
    "sigma_calibration",
    "depth_rmse_delta1",
    "depth_err_key",
    "depth_count_key",
    "metric_names",
    "LayoutEvaluator",
    "evaluate_predictions",
]

N_DEPTH_BINS = 10  # labels 1..10; label 10 is open-ended (d_gt >= 9 m)
DEPTH_BIN_WIDTH_M = 1.0
DELTA1_THRESHOLD = 1.25
SIGMA_COVERAGE_IDEAL = 0.6827  # P(|y - mu| < sigma) for a calibrated Gaussian
SIGMA_MIN = 1e-9  # radians; sigma is floored here in the NLL


def depth_err_key(k: int) -> str:
    return f"depth_err_{k}m"


def depth_count_key(k: int) -> str:
    return f"depth_count_{k}m"


def metric_names() -> list[str]:
    """Every flat scalar metric name :meth:`LayoutEvaluator.evaluate` returns."""
    names = [depth_err_key(k) for k in range(1, N_DEPTH_BINS + 1)]
    names += [depth_count_key(k) for k in range(1, N_DEPTH_BINS + 1)]
    return names + [
        "depth_err_mean",
        "far_depth_err",
        "iou2d",
        "iou3d",
        "area_err_m2",
        "area_err_pct",
        "floor_px_err",
        "sigma_coverage",
        "sigma_nll",
        "rmse",
        "delta1",
        "depth_head_err_mean",
        "merged_frac",
        "n_samples",
        "n_columns",
    ]


# --------------------------------------------------------------------------------------
# Per-column depth
# --------------------------------------------------------------------------------------
def depth_bin_labels(gt_depth_m: np.ndarray) -> np.ndarray:
    """Bin label per ground-truth depth: ``k`` for ``k-1 <= d < k`` (k = 1..9), 10 for ``d >= 9``.

    Non-finite or negative depths get label 0 (not binned). Same shape as the input, int64.
    """
    d = np.asarray(gt_depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d >= 0)
    lab = (
        np.minimum(np.floor(np.where(ok, d, 0.0) / DEPTH_BIN_WIDTH_M), N_DEPTH_BINS - 1).astype(np.int64) + 1
    )
    return np.where(ok, lab, 0)


def floor_depth_m(
    floor_lat: np.ndarray, camera_height_m: float | np.ndarray, max_depth_m: float = MAX_DEPTH_M
) -> np.ndarray:
    """Clipped horizontal depth of a predicted floor boundary, ``(W,)`` or ``(B, W)``."""
    lat = np.asarray(floor_lat, dtype=np.float64)
    return clip_depth(geometry.floor_lat_to_depth(lat, _height_like(camera_height_m, lat)), max_depth_m)


def depth_error_by_bin(
    pred_depth_m: np.ndarray,
    gt_depth_m: np.ndarray,
    valid: np.ndarray | None = None,
    max_depth_m: float = MAX_DEPTH_M,
) -> dict[int, tuple[float, int]]:
    """Mean absolute depth error per ground-truth depth bin.

    Bins: label ``k`` holds ground-truth depths ``k - 1 <= d < k`` (metres) for
    ``k = 1..9``; label ``10`` holds ``d >= 9`` (open-ended tail). So ``d = 1.0`` is in
    bin 2 and ``d = 9.5`` and ``d = 30`` are in bin 10.

    Args:
        pred_depth_m: predicted horizontal depths, any shape; non-finite values (a
            boundary at the horizon gives ``inf``) are set to ``max_depth_m`` and all
            values clipped to ``[MIN_DEPTH_M, max_depth_m]`` before the error is taken.
        gt_depth_m: ground-truth depths, same shape; non-finite or negative ones are
            left out.
        valid: optional boolean mask, same shape; ``False`` columns are left out.
        max_depth_m: the clip for predictions (default 50 m).

    Returns:
        ``{k: (mean_abs_error_m, count)}`` for ``k = 1..10``; an empty bin is ``(nan, 0)``.
    """
    gt = np.asarray(gt_depth_m, dtype=np.float64)
    pred = clip_depth(pred_depth_m, max_depth_m)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} != ground-truth shape {gt.shape}")
    ok = _valid_columns(gt, valid)
    lab = depth_bin_labels(gt)[ok]
    err = np.abs(pred[ok] - gt[ok])
    sums = np.bincount(lab, weights=err, minlength=N_DEPTH_BINS + 1)
    counts = np.bincount(lab, minlength=N_DEPTH_BINS + 1)
    return {
        k: ((float(sums[k] / counts[k]), int(counts[k])) if counts[k] else (math.nan, 0))
        for k in range(1, N_DEPTH_BINS + 1)
    }


# --------------------------------------------------------------------------------------
# Polygons
# --------------------------------------------------------------------------------------
def star_polygon(
    floor_lat: np.ndarray, camera_height_m: float, max_depth_m: float = MAX_DEPTH_M
) -> np.ndarray:
    """Per-column floor boundary ``(W,)`` -> predicted polygon ``(W, 2)``, depths clipped.

    Like :func:`u2rle.geometry.boundary_to_polygon` (one vertex per column, no
    post-processing) but a boundary at the horizon gives a vertex at ``max_depth_m``
    instead of an error.
    """
    lat = np.asarray(floor_lat, dtype=np.float64).ravel()
    depth = clip_depth(geometry.floor_lat_to_depth(lat, camera_height_m), max_depth_m)
    return depth[:, None] * geometry.lon_to_dir(geometry.column_lons(len(lat)))


def polygon_iou(pred_polygon_m: np.ndarray, gt_polygon_m: np.ndarray) -> tuple[float, str]:
    """2D IoU with a status: ``(iou, "ok" | "repaired" | failure reason)``.

    A prediction that cannot be made polygonal scores 0 with its failure reason
    (``bad_shape``, ``nonfinite_vertices``, ``too_few_vertices``, ``unrepairable``).
    Raises ``ValueError`` when the ground-truth polygon cannot be made valid.
    """
    gt, gt_status = _to_geometry(gt_polygon_m)
    if gt is None:
        raise ValueError(f"ground-truth polygon is not usable: {gt_status}")
    pred, status = _to_geometry(pred_polygon_m)
    if pred is None:
        return 0.0, status
    inter = shapely.intersection(pred, gt).area
    union = pred.area + gt.area - inter
    return (float(np.clip(inter / union, 0.0, 1.0)) if union > 0 else 0.0), status


def iou_2d(pred_polygon_m: np.ndarray, gt_polygon_m: np.ndarray) -> float:
    """2D IoU (a fraction in [0, 1]) of two ``(N, 2)`` floor polygons in metres.

    The prediction is used as given (no post-processing); an invalid one is repaired with
    ``shapely.make_valid`` (polygonal parts kept) and an unrepairable one scores 0 (use
    :func:`polygon_iou` to get the reason).
    """
    return polygon_iou(pred_polygon_m, gt_polygon_m)[0]


def _prism_iou(area_pred: float, area_gt: float, area_inter: float, h_pred: float, h_gt: float) -> float:
    inter = area_inter * min(h_pred, h_gt)
    union = area_pred * h_pred + area_gt * h_gt - inter
    return float(np.clip(inter / union, 0.0, 1.0)) if union > 0 else 0.0


def iou_3d(
    pred_polygon_m: np.ndarray,
    gt_polygon_m: np.ndarray,
    pred_ceiling_height_m: float,
    gt_ceiling_height_m: float,
) -> float:
    """3D IoU of two prisms standing on the same floor (heights in metres).

    Intersection volume = floor intersection area x ``min(h_pred, h_gt)``; union =
    ``A_pred h_pred + A_gt h_gt - intersection``. Polygons are handled as in :func:`iou_2d`.
    """
    for name, h in (
        ("pred_ceiling_height_m", pred_ceiling_height_m),
        ("gt_ceiling_height_m", gt_ceiling_height_m),
    ):
        if not (np.isfinite(h) and h > 0):
            raise ValueError(f"{name} must be a positive finite height, got {h}")
    gt, gt_status = _to_geometry(gt_polygon_m)
    if gt is None:
        raise ValueError(f"ground-truth polygon is not usable: {gt_status}")
    pred, _ = _to_geometry(pred_polygon_m)
    if pred is None:
        return 0.0
    inter = shapely.intersection(pred, gt).area
    return _prism_iou(pred.area, gt.area, inter, float(pred_ceiling_height_m), float(gt_ceiling_height_m))


def estimate_ceiling_height_m(floor_lat: np.ndarray, ceil_lat: np.ndarray, camera_height_m: float) -> float:
    """Room height from predicted floor and ceiling boundaries ``(W,)``.

    Per column the floor boundary gives the wall distance ``d = h_cam / tan(-floor_lat)``
    and the ceiling boundary above it the height ``h_cam + d * tan(ceil_lat)``; the
    estimate is the median over the columns where ``d`` is finite and
    ``ceil_lat > 0``. Returns ``nan`` when no column qualifies.
    """
    d = geometry.floor_lat_to_depth(np.asarray(floor_lat, dtype=np.float64), camera_height_m)
    c = np.asarray(ceil_lat, dtype=np.float64)
    ok = np.isfinite(d) & np.isfinite(c) & (c > 0) & (c < np.pi / 2)
    if not ok.any():
        return math.nan
    return float(np.median(camera_height_m + d[ok] * np.tan(c[ok])))


def area_error(pred_polygon_m: np.ndarray, gt_polygon_m: np.ndarray) -> tuple[float, float]:
    """``(|A_pred - A_gt| in m^2, 100 |A_pred - A_gt| / A_gt in %)``; an unusable prediction has area 0."""
    gt, gt_status = _to_geometry(gt_polygon_m)
    if gt is None:
        raise ValueError(f"ground-truth polygon is not usable: {gt_status}")
    pred, _ = _to_geometry(pred_polygon_m)
    a_pred = 0.0 if pred is None else pred.area
    err = abs(a_pred - gt.area)
    return float(err), float(100.0 * err / gt.area)


# --------------------------------------------------------------------------------------
# Per-column boundary and uncertainty
# --------------------------------------------------------------------------------------
def floor_pixel_error(pred_floor_lat: np.ndarray, gt_floor_lat: np.ndarray, height_px: int) -> np.ndarray:
    """Per-column floor-boundary error in pixels of an ``height_px``-row image: ``|dlat| H / pi``."""
    return (
        np.abs(np.asarray(pred_floor_lat, np.float64) - np.asarray(gt_floor_lat, np.float64))
        * height_px
        / np.pi
    )


def sigma_calibration(
    mu_lat: np.ndarray, sigma_lat: np.ndarray, gt_lat: np.ndarray, valid: np.ndarray | None = None
) -> tuple[float, float, int]:
    """Calibration of the predicted floor-boundary sigma (radians).

    Returns ``(coverage, mean_nll, count)``: the fraction of columns with
    ``|y - mu| < sigma`` (ideal: ``SIGMA_COVERAGE_IDEAL`` = 68.3 %) and the mean Gaussian
    negative log likelihood ``log sigma + (y - mu)^2 / (2 sigma^2) + log(2 pi) / 2`` (in
    latitude radians; sigma floored at ``SIGMA_MIN``). Non-finite entries are left out.
    """
    mu, sigma, y = (np.asarray(a, dtype=np.float64) for a in (mu_lat, sigma_lat, gt_lat))
    ok = np.isfinite(mu) & np.isfinite(sigma) & np.isfinite(y)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    n = int(ok.sum())
    if n == 0:
        return math.nan, math.nan, 0
    r = np.abs(y[ok] - mu[ok])
    s = np.maximum(sigma[ok], SIGMA_MIN)
    nll = np.log(s) + r**2 / (2 * s**2) + 0.5 * math.log(2 * math.pi)
    return float(np.mean(r < s)), float(np.mean(nll)), n


def depth_rmse_delta1(pred_depth_m: np.ndarray, gt_depth_m: np.ndarray) -> tuple[float, float]:
    """``(rmse_m, delta1)`` over the given columns (already valid and clipped)."""
    p = np.asarray(pred_depth_m, dtype=np.float64)
    g = np.asarray(gt_depth_m, dtype=np.float64)
    if p.size == 0:
        return math.nan, math.nan
    rmse = float(np.sqrt(np.mean((p - g) ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(p / g, g / p)
    return rmse, float(np.mean(ratio < DELTA1_THRESHOLD))


# --------------------------------------------------------------------------------------
# The evaluator
# --------------------------------------------------------------------------------------
def _batch(a: np.ndarray | None, name: str, shape: tuple[int, int] | None = None) -> np.ndarray | None:
    if a is None:
        return None
    arr = np.asarray(a)
    arr = arr[None] if arr.ndim == 1 else arr
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected (W,) or (B, W), got shape {np.shape(a)}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def _per_sample(value: Any, b: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        return np.full(b, float(arr[0]))
    if arr.size != b:
        raise ValueError(f"{name}: expected a scalar or {b} values, got {arr.size}")
    return arr


class LayoutEvaluator:
    """Pools per-column errors and averages per-sample scores (detectron2-style evaluator).

    >>> ev = LayoutEvaluator()
    >>> ev.reset()
    >>> ev.process(pred_floor_lat, gt_depth_m, camera_height_m, gt_polygons_m)  # doctest: +SKIP
    >>> metrics = ev.evaluate()  # doctest: +SKIP

    Depth bins and ``depth_err_mean`` / ``far_depth_err`` / ``floor_px_err`` /
    ``sigma_*`` / ``merged_frac`` pool columns over all samples (sum of errors / count);
    ``iou2d``, ``iou3d``, ``area_err_*``, ``rmse``, ``delta1`` average per-sample values.
    A sample whose ground-truth polygon is unusable is left out of the polygon metrics
    and counted in ``failed["gt_polygon_invalid"]``; a prediction that cannot be made
    polygonal scores IoU 0 (area 0) and is counted in ``failed["iou2d:<reason>"]``; a
    missing ceiling estimate scores 3D IoU 0, counted in ``failed["iou3d:no_ceiling_estimate"]``.
    """

    def __init__(self, max_depth_m: float = MAX_DEPTH_M, far_depth_m: float = FAR_DEPTH_M) -> None:
        if not (max_depth_m > MIN_DEPTH_M and far_depth_m >= 0):
            raise ValueError("max_depth_m must exceed MIN_DEPTH_M and far_depth_m must be >= 0")
        self.max_depth_m = float(max_depth_m)
        self.far_depth_m = float(far_depth_m)
        self.reset()

    def reset(self) -> None:
        self._bin_sum = np.zeros(N_DEPTH_BINS + 1)
        self._bin_count = np.zeros(N_DEPTH_BINS + 1, dtype=np.int64)
        self._far = [0.0, 0]
        self._px = [0.0, 0]
        self._head = [0.0, 0]
        self._sigma = [0.0, 0.0, 0]  # covered, nll sum, count
        self._merged = [0, 0]
        self._per_sample: dict[str, list[float]] = {
            k: [] for k in ("iou2d", "iou3d", "area_m2", "area_pct", "rmse", "delta1")
        }
        self._n_samples = 0
        self.failed: Counter = Counter()
        self.notes: Counter = Counter()

    def process(
        self,
        pred_floor_lat: np.ndarray,
        gt_depth_m: np.ndarray,
        camera_height_m: float | np.ndarray,
        gt_polygons_m: np.ndarray | Sequence[np.ndarray] | None,
        *,
        gt_floor_lat: np.ndarray | None = None,
        valid: np.ndarray | None = None,
        pred_ceil_lat: np.ndarray | None = None,
        gt_ceiling_height_m: float | np.ndarray | None = None,
        sigma_lat: np.ndarray | None = None,
        merged_mask: np.ndarray | None = None,
        pred_depth_head_m: np.ndarray | None = None,
    ) -> None:
        """Add one sample (``(W,)`` arrays) or a batch (``(B, W)``).

        Args:
            pred_floor_lat: predicted floor boundary (radians, < 0).
            gt_depth_m: ground-truth wall distance per column (metres).
            camera_height_m: scalar or ``(B,)`` (metres).
            gt_polygons_m: the ground-truth floor polygon ``(M, 2)`` (one sample) or a
                list of ``B`` of them; ``None`` skips the polygon metrics.
            gt_floor_lat: ground-truth floor boundary; derived from ``gt_depth_m`` if omitted.
            valid: columns that count in the per-column metrics (default: finite GT depth).
            pred_ceil_lat, gt_ceiling_height_m: for 3D IoU (both needed).
            sigma_lat: initial-stage sigma, for the calibration metrics.
            merged_mask: columns taken from the refinement stage, for ``merged_frac``.
            pred_depth_head_m: the depth head's output, for ``depth_head_err_mean``.
        """
        pred = _batch(np.asarray(pred_floor_lat, dtype=np.float64), "pred_floor_lat")
        b, w = pred.shape
        gt = _batch(np.asarray(gt_depth_m, dtype=np.float64), "gt_depth_m", (b, w))
        h = _per_sample(camera_height_m, b, "camera_height_m")
        ok = _valid_columns(gt, _batch(valid, "valid", (b, w)))

        raw_depth = geometry.floor_lat_to_depth(pred, h[:, None])
        clipped = ~(np.isfinite(raw_depth) & (raw_depth >= MIN_DEPTH_M) & (raw_depth <= self.max_depth_m))
        if clipped.any():
            self.notes["pred_depth_clipped"] += int(clipped.sum())
        depth = clip_depth(raw_depth, self.max_depth_m)
        err = np.abs(depth - gt)

        # depth bins (pooled)
        lab = depth_bin_labels(gt)[ok]
        self._bin_sum += np.bincount(lab, weights=err[ok], minlength=N_DEPTH_BINS + 1)
        self._bin_count += np.bincount(lab, minlength=N_DEPTH_BINS + 1)
        far = ok & (gt >= self.far_depth_m)
        self._far[0] += float(err[far].sum())
        self._far[1] += int(far.sum())

        # floor-boundary pixel error on the clipped boundary
        gt_lat = _batch(gt_floor_lat, "gt_floor_lat", (b, w))
        if gt_lat is None:
            gt_lat = geometry.depth_to_floor_lat(gt, h[:, None])
        pred_lat = geometry.depth_to_floor_lat(depth, h[:, None])
        px = floor_pixel_error(pred_lat, gt_lat, w // 2)
        px_ok = ok & np.isfinite(px)
        self._px[0] += float(px[px_ok].sum())
        self._px[1] += int(px_ok.sum())

        if sigma_lat is not None:
            sig = _batch(np.asarray(sigma_lat, dtype=np.float64), "sigma_lat", (b, w))
            cov, nll, n = sigma_calibration(pred, sig, gt_lat, ok)
            if n:
                self._sigma[0] += cov * n
                self._sigma[1] += nll * n
                self._sigma[2] += n
        if merged_mask is not None:
            m = _batch(np.asarray(merged_mask, dtype=bool), "merged_mask", (b, w))
            self._merged[0] += int(m.sum())
            self._merged[1] += m.size
        if pred_depth_head_m is not None:
            head = clip_depth(_batch(pred_depth_head_m, "pred_depth_head_m", (b, w)), self.max_depth_m)
            self._head[0] += float(np.abs(head - gt)[ok].sum())
            self._head[1] += int(ok.sum())

        for i in range(b):
            r, d1 = depth_rmse_delta1(depth[i][ok[i]], gt[i][ok[i]])
            if np.isfinite(r):
                self._per_sample["rmse"].append(r)
                self._per_sample["delta1"].append(d1)

        # polygon metrics
        if gt_polygons_m is not None:
            polys = (
                [gt_polygons_m]
                if (isinstance(gt_polygons_m, np.ndarray) and gt_polygons_m.ndim == 2)
                else list(gt_polygons_m)
            )
            if len(polys) != b:
                raise ValueError(f"got {len(polys)} ground-truth polygons for a batch of {b}")
            ceil = _batch(pred_ceil_lat, "pred_ceil_lat", (b, w))
            gt_ch = (
                None
                if gt_ceiling_height_m is None
                else _per_sample(gt_ceiling_height_m, b, "gt_ceiling_height_m")
            )
            for i in range(b):
                self._process_polygon(
                    pred[i],
                    h[i],
                    polys[i],
                    None if ceil is None else ceil[i],
                    None if gt_ch is None else gt_ch[i],
                )
        self._n_samples += b

    def _process_polygon(
        self,
        pred_lat: np.ndarray,
        h: float,
        gt_poly: np.ndarray,
        ceil_lat: np.ndarray | None,
        gt_ch: float | None,
    ) -> None:
        gt, gt_status = _to_geometry(gt_poly)
        if gt is None:
            self.failed["gt_polygon_invalid"] += 1
            return
        if gt_status == "repaired":
            self.notes["gt_polygon_repaired"] += 1
        pred, status = _to_geometry(star_polygon(pred_lat, h, self.max_depth_m))
        if pred is None:
            self.failed[f"iou2d:{status}"] += 1
            a_pred, a_inter = 0.0, 0.0
        else:
            if status == "repaired":
                self.notes["pred_polygon_repaired"] += 1
            a_pred, a_inter = pred.area, shapely.intersection(pred, gt).area
        union = a_pred + gt.area - a_inter
        self._per_sample["iou2d"].append(float(np.clip(a_inter / union, 0, 1)) if union > 0 else 0.0)
        err = abs(a_pred - gt.area)
        self._per_sample["area_m2"].append(err)
        self._per_sample["area_pct"].append(100.0 * err / gt.area)
        if ceil_lat is not None and gt_ch is not None:
            h_pred = estimate_ceiling_height_m(pred_lat, ceil_lat, h)
            if not (np.isfinite(h_pred) and h_pred > 0):
                self.failed["iou3d:no_ceiling_estimate"] += 1
                self._per_sample["iou3d"].append(0.0)
            elif not (np.isfinite(gt_ch) and gt_ch > 0):
                self.failed["iou3d:gt_ceiling_height_invalid"] += 1
            else:
                self._per_sample["iou3d"].append(_prism_iou(a_pred, gt.area, a_inter, h_pred, float(gt_ch)))

    def evaluate(self) -> dict[str, Any]:
        """The flat metric dict (see the module docstring for the names)."""

        def ratio(num: float, den: float) -> float:
            return float(num / den) if den else math.nan

        def mean(key: str) -> float:
            vals = self._per_sample[key]
            return float(np.mean(vals)) if vals else math.nan

        out: dict[str, Any] = {}
        for k in range(1, N_DEPTH_BINS + 1):
            out[depth_err_key(k)] = ratio(self._bin_sum[k], self._bin_count[k])
        for k in range(1, N_DEPTH_BINS + 1):
            out[depth_count_key(k)] = int(self._bin_count[k])
        out["depth_err_mean"] = ratio(self._bin_sum.sum(), self._bin_count.sum())
        out["far_depth_err"] = ratio(*self._far)
        out["iou2d"] = mean("iou2d")
        out["iou3d"] = mean("iou3d")
        out["area_err_m2"] = mean("area_m2")
        out["area_err_pct"] = mean("area_pct")
        out["floor_px_err"] = ratio(*self._px)
        out["sigma_coverage"] = ratio(self._sigma[0], self._sigma[2])
        out["sigma_nll"] = ratio(self._sigma[1], self._sigma[2])
        out["rmse"] = mean("rmse")
        out["delta1"] = mean("delta1")
        out["depth_head_err_mean"] = ratio(*self._head)
        out["merged_frac"] = ratio(*self._merged)
        out["n_samples"] = self._n_samples
        out["n_columns"] = int(self._bin_count.sum())
        out["failed"] = dict(self.failed)
        out["notes"] = dict(self.notes)
        return out


def evaluate_predictions(
    pset: PredictionSet, policy: MergePolicy, max_depth_m: float = MAX_DEPTH_M
) -> dict[str, dict[str, Any]]:
    """Score the cached stages and their merge: rows ``initial``, ``refine``, ``merged``.

    ``refine`` and ``merged`` are present only when the set has refinement outputs. The
    merged row takes, per column where ``policy`` merges, the refinement stage's floor
    boundary (``policy.heads == "floor"``, the paper: ceiling boundary and depth head stay
    the initial stage's) or also its ceiling boundary and depth-head output
    (``"floor+ceil+depth"``); ``merged_frac`` is the fraction of all columns merged. Sigma
    calibration is reported on the initial row only.
    """
    common = {
        "gt_depth_m": pset.gt_depth_m,
        "camera_height_m": pset.camera_height_m,
        "gt_polygons_m": pset.gt_polygons,
        "gt_floor_lat": pset.gt_floor_lat,
        "valid": pset.valid,
        "gt_ceiling_height_m": pset.ceiling_height_m,
    }
    rows: dict[str, dict[str, Any]] = {}
    ev = LayoutEvaluator(max_depth_m=max_depth_m)
    ev.process(
        pset.init_floor_lat,
        pred_ceil_lat=pset.init_ceil_lat,
        sigma_lat=pset.init_sigma_lat,
        pred_depth_head_m=pset.init_depth_m,
        **common,
    )
    rows["initial"] = ev.evaluate()
    if pset.ref_floor_lat is None:
        return rows
    ev.reset()
    ev.process(
        pset.ref_floor_lat, pred_ceil_lat=pset.ref_ceil_lat, pred_depth_head_m=pset.ref_depth_m, **common
    )
    rows["refine"] = ev.evaluate()

    floor, mask = policy.apply(
        pset.init_floor_lat, pset.ref_floor_lat, pset.init_sigma_lat, pset.camera_height_m
    )

    def pick(init: np.ndarray | None, ref: np.ndarray | None) -> np.ndarray | None:
        if policy.heads == "floor" or init is None or ref is None:
            return init
        return np.where(mask, ref, init)

    ev.reset()
    ev.process(
        floor,
        pred_ceil_lat=pick(pset.init_ceil_lat, pset.ref_ceil_lat),
        merged_mask=mask,
        pred_depth_head_m=pick(pset.init_depth_m, pset.ref_depth_m),
        **common,
    )
    rows["merged"] = ev.evaluate()
    rows["merged"]["policy"] = policy.to_dict()
    return rows
