"""Uncertainty-guided merge of the two stages, and a policy search on cached predictions.

Paper (U2RLE, "Uncertainty-guided Merging"): the initial stage predicts per column a
floor boundary mean ``mu`` and standard deviation ``sigma`` (latitudes, radians, positive
up, so the floor boundary is negative). The uncertainty in metres is

    U = |Proj(mu + sigma) - Proj(mu)|,   Proj = floor latitude -> depth
                                               (:func:`u2rle.geometry.floor_lat_to_depth`)

``mu + sigma`` is the bound on the far side (closer to the horizon); a bound at or past
the horizon has infinite depth, so ``U = inf`` (never ``NaN``). A column takes the
refinement stage's floor boundary when ``U > 0.2 m`` and the distance estimated from the
initial stage's boundary is ``> 5 m``; otherwise it keeps the initial one.

Blended merge (``refine_weight`` ``w < 1``, an extension; ``w = 1`` is the paper): a merged
column's wall distance is ``w d_ref + (1 - w) d_init`` (both clipped at
:data:`~u2rle.scoring.MAX_DEPTH_M`, as the metrics clip them) instead of ``d_ref``. Where
the two stages miss a far wall in opposite directions (the initial stage short, the
refinement stage long) the blend cancels part of both errors; the weight is chosen on
validation like the thresholds.

Policy search (no retraining): :func:`search_policy` scores a whole grid of thresholds
at once from a :class:`~u2rle.predictions.PredictionSet`. Whether a column merges is
monotone in both thresholds, so columns are bucketed by where their ``(U, d_init)``
falls among the grid values and a reversed 2-D cumulative sum gives every grid cell's
total at once. For the 2D IoU objective the merged polygon is star-shaped around the
camera; its intersection with the ground-truth polygon is a sum over the wedges between
adjacent columns, and each wedge only depends on whether its two columns merge, so the
same cumulative-sum trick applies per sample (exact, see :class:`PolicyScorer`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from u2rle import geometry
from u2rle.objectives import get_objective, merge_objectives
from u2rle.predictions import PredictionSet
from u2rle.scoring import FAR_DEPTH_M, MAX_DEPTH_M, clip_depth
from u2rle.scoring import camera_height_like as _height_like
from u2rle.scoring import to_geometry as _to_geometry
from u2rle.scoring import valid_columns as _valid_columns

__all__ = [
    "MERGE_MODES",
    "SEARCH_MODES",
    "MERGE_HEADS",
    "DEFAULT_U_THRESHOLD_M",
    "DEFAULT_DISTANCE_THRESHOLD_M",
    "DEFAULT_U_GRID",
    "DEFAULT_D_GRID",
    "DEFAULT_W_GRID",
    "uncertainty_m",
    "blend_floor_lat",
    "MergePolicy",
    "PolicyScorer",
    "PolicySearchResult",
    "search_policy",
]

DEFAULT_U_THRESHOLD_M = 0.2  # the paper's uncertainty threshold (metres)
DEFAULT_DISTANCE_THRESHOLD_M = 5.0  # the paper's distance threshold (metres)
MERGE_MODES = ("u2rle", "initial", "refine", "distance", "uncertainty")
SEARCH_MODES = ("u2rle", "distance", "uncertainty")
# what a merged column takes from the refinement stage: its floor boundary (the paper), or
# also its ceiling boundary and depth head (so a column's heights come from one stage)
MERGE_HEADS = ("floor", "floor+ceil+depth")
DEFAULT_U_GRID = np.round(np.arange(0.0, 2.0 + 1e-9, 0.05), 6)  # 41 values, metres
DEFAULT_D_GRID = np.round(np.arange(0.0, 12.0 + 1e-9, 0.25), 6)  # 49 values, metres
DEFAULT_W_GRID = np.round(np.arange(0.0, 1.0 + 1e-9, 0.1), 6)  # 11 refinement weights of a blended merge


def uncertainty_m(
    mu_lat: np.ndarray, sigma_lat: np.ndarray, camera_height_m: float | np.ndarray
) -> np.ndarray:
    """Floor-boundary uncertainty in metres, ``U = |Proj(mu + sigma) - Proj(mu)|``.

    Args:
        mu_lat: floor boundary mean, ``(W,)`` or ``(B, W)`` (radians, negative below the horizon).
        sigma_lat: its standard deviation, same shape (radians).
        camera_height_m: scalar, or ``(B,)`` for a ``(B, W)`` batch (metres).

    Returns:
        ``U`` with the shape of ``mu_lat``; ``inf`` where ``mu + sigma`` (or ``mu``) is at
        or past the horizon, never ``NaN``.
    """
    mu = np.asarray(mu_lat, dtype=np.float64)
    sigma = np.asarray(sigma_lat, dtype=np.float64)
    h = _height_like(camera_height_m, mu)
    d_mu = geometry.floor_lat_to_depth(mu, h)
    d_far = geometry.floor_lat_to_depth(mu + sigma, h)
    finite = np.isfinite(d_mu) & np.isfinite(d_far)
    with np.errstate(invalid="ignore"):
        return np.where(finite, np.abs(d_far - d_mu), np.inf)


def _check_weight(w: Any, name: str = "MergePolicy.refine_weight") -> float:
    if isinstance(w, bool) or not isinstance(w, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number in [0, 1], got {w!r}")
    if not 0.0 <= float(w) <= 1.0:
        raise ValueError(f"{name} must be in [0, 1] (1: take the refinement stage, the paper), got {w}")
    return float(w)


def blend_floor_lat(
    initial_floor_lat: np.ndarray,
    refine_floor_lat: np.ndarray,
    refine_weight: float,
    camera_height_m: float | np.ndarray,
    max_depth_m: float = MAX_DEPTH_M,
) -> np.ndarray:
    """Floor latitude of the blended wall distance ``w d_ref + (1 - w) d_init``.

    Both distances are clipped at ``max_depth_m`` first (a boundary at or above the horizon
    counts as that far), so the blend is finite; ``w = 1`` returns ``refine_floor_lat``
    unchanged.
    """
    w = _check_weight(refine_weight, "refine_weight")
    ref = np.asarray(refine_floor_lat, dtype=np.float64)
    if w == 1.0:
        return ref.copy()
    init = np.asarray(initial_floor_lat, dtype=np.float64)
    h = _height_like(camera_height_m, init)
    d_init = clip_depth(geometry.floor_lat_to_depth(init, h), max_depth_m)
    d_ref = clip_depth(geometry.floor_lat_to_depth(ref, h), max_depth_m)
    return geometry.depth_to_floor_lat(w * d_ref + (1.0 - w) * d_init, h)


@dataclass(frozen=True)
class MergePolicy:
    """Which columns take the refinement stage's floor boundary.

    Attributes:
        u_threshold: uncertainty threshold ``U > u_threshold`` (metres, >= 0).
        distance_threshold: distance threshold on the initial stage's estimated wall
            distance, ``d_init > distance_threshold`` (metres, >= 0).
        mode: ``"u2rle"`` (both conditions, the paper), ``"initial"`` (never merge),
            ``"refine"`` (always), ``"distance"`` (``d_init`` alone: the paper's
            "merge on predicted depth alone" baseline), ``"uncertainty"`` (``U`` alone).
        heads: what a merged column takes from the refinement stage: ``"floor"`` (its
            floor boundary only, the paper) or ``"floor+ceil+depth"`` (also its ceiling
            boundary and depth-head output).
        refine_weight: ``w`` in ``[0, 1]``: a merged column's wall distance is
            ``w d_ref + (1 - w) d_init`` (:func:`blend_floor_lat`); ``1`` takes the
            refinement stage's boundary (the paper). A blend is of floor boundaries only,
            so ``w < 1`` needs ``heads="floor"``.
    """

    u_threshold: float = DEFAULT_U_THRESHOLD_M
    distance_threshold: float = DEFAULT_DISTANCE_THRESHOLD_M
    mode: str = "u2rle"
    heads: str = "floor"
    refine_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("u_threshold", "distance_threshold"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"MergePolicy.{name} must be a number, got {v!r}")
            if math.isnan(v) or v < 0:
                raise ValueError(f"MergePolicy.{name} must be >= 0 (metres), got {v}")
            object.__setattr__(self, name, float(v))
        if self.mode not in MERGE_MODES:
            raise ValueError(f"MergePolicy.mode must be one of {MERGE_MODES}, got {self.mode!r}")
        if self.heads not in MERGE_HEADS:
            raise ValueError(f"MergePolicy.heads must be one of {MERGE_HEADS}, got {self.heads!r}")
        object.__setattr__(self, "refine_weight", _check_weight(self.refine_weight))
        if self.refine_weight < 1.0 and self.heads != "floor":
            raise ValueError(f"MergePolicy.refine_weight {self.refine_weight:g} blends floor boundaries only; "
                             f"heads must be 'floor', got {self.heads!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MergePolicy:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"MergePolicy: unknown keys {sorted(unknown)}")
        return cls(**d)

    def merge_mask(
        self, initial_floor_lat: np.ndarray, sigma_lat: np.ndarray, camera_height_m: float | np.ndarray
    ) -> np.ndarray:
        """Boolean mask, shape of ``initial_floor_lat``: ``True`` where the refinement is taken."""
        init = np.asarray(initial_floor_lat, dtype=np.float64)
        if self.mode == "initial":
            return np.zeros(init.shape, dtype=bool)
        if self.mode == "refine":
            return np.ones(init.shape, dtype=bool)
        mask = np.ones(init.shape, dtype=bool)
        if self.mode in ("u2rle", "uncertainty"):
            mask &= uncertainty_m(init, sigma_lat, camera_height_m) > self.u_threshold
        if self.mode in ("u2rle", "distance"):
            d_init = geometry.floor_lat_to_depth(init, _height_like(camera_height_m, init))
            mask &= d_init > self.distance_threshold
        return mask

    def apply(
        self,
        initial_floor_lat: np.ndarray,
        refine_floor_lat: np.ndarray | None,
        sigma_lat: np.ndarray,
        camera_height_m: float | np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Merge the two stages' floor boundaries, ``(W,)`` or ``(B, W)``.

        Returns ``(floor_lat, merged_mask)``: a merged column takes the refinement stage's
        boundary, or with ``refine_weight < 1`` the blend (:func:`blend_floor_lat`);
        ``refine_floor_lat`` may be ``None`` only in mode ``"initial"``.
        """
        init = np.asarray(initial_floor_lat, dtype=np.float64)
        if np.shape(sigma_lat) != init.shape:
            raise ValueError(f"sigma_lat shape {np.shape(sigma_lat)} != initial_floor_lat shape {init.shape}")
        mask = self.merge_mask(init, sigma_lat, camera_height_m)
        if refine_floor_lat is None:
            if self.mode != "initial":
                raise ValueError(f"mode {self.mode!r} needs the refinement stage's floor boundary")
            return init.copy(), mask
        ref = np.asarray(refine_floor_lat, dtype=np.float64)
        if ref.shape != init.shape:
            raise ValueError(f"refine_floor_lat shape {ref.shape} != initial_floor_lat shape {init.shape}")
        if self.refine_weight < 1.0:
            ref = blend_floor_lat(init, ref, self.refine_weight, camera_height_m)
        return np.where(mask, ref, init), mask


# --------------------------------------------------------------------------------------
# Exact wedge-wise intersection of a star-shaped prediction with the ground truth
# --------------------------------------------------------------------------------------
def _cross(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


def _oriented_rings(polygon: np.ndarray | shapely.Geometry) -> list[np.ndarray]:
    """The boundary rings of a floor region, each ``(M, 2)``, oriented so the interior is on the left.

    An ``(M, 2)`` array is one ring, turned counter-clockwise; a shapely (multi)polygon
    gives its exteriors counter-clockwise and its holes clockwise.
    """
    if isinstance(polygon, shapely.Geometry):
        rings = []
        for part in shapely.get_parts(shapely.orient_polygons(polygon)):
            if part.geom_type != "Polygon" or part.is_empty:
                continue
            for ring in (part.exterior, *part.interiors):
                rings.append(np.asarray(ring.coords, dtype=np.float64)[:-1])
        return rings
    p = np.asarray(polygon, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    if float(np.dot(x[:-1], y[1:]) - np.dot(y[:-1], x[1:]) + x[-1] * y[0] - y[-1] * x[0]) < 0:
        p = p[::-1]
    return [p]


def _edge_pairs(rings: list[list[np.ndarray]], width: int) -> dict[str, np.ndarray]:
    """All (GT edge, column wedge) pairs whose angular ranges overlap, for many samples.

    ``rings[s]`` are sample ``s``'s oriented boundary rings. Wedge ``k`` spans the
    longitudes ``[theta_0 + k Delta, theta_0 + (k + 1) Delta]`` between column ``k`` and
    column ``k + 1`` (mod W), ``Delta = 2 pi / W``.
    """
    two_pi = 2 * np.pi
    delta = two_pi / width
    theta0 = float(geometry.column_lons(width)[0])
    ps, qs, sid = [], [], []
    for s, sample_rings in enumerate(rings):
        for p in sample_rings:
            ps.append(p)
            qs.append(np.concatenate([p[1:], p[:1]]))
            sid.append(np.full(len(p), s, dtype=np.int64))
    p = np.concatenate(ps) if ps else np.zeros((0, 2))
    q = np.concatenate(qs) if qs else np.zeros((0, 2))
    sid = np.concatenate(sid) if sid else np.zeros(0, dtype=np.int64)
    cpq = _cross(p[:, 0], p[:, 1], q[:, 0], q[:, 1])
    keep = np.abs(cpq) > 1e-14  # an edge on a line through the camera covers no angle
    p, q, sid, cpq = p[keep], q[keep], sid[keep], cpq[keep]
    tp, tq = geometry.xy_to_lon(p), geometry.xy_to_lon(q)
    dtheta = np.mod(tq - tp + np.pi, two_pi) - np.pi  # signed, in [-pi, pi)
    sign = np.sign(cpq)  # +1: the edge turns counter-clockwise around the camera (an exit)
    lo = np.where(dtheta > 0, tp, tq)
    span = np.abs(dtheta)
    lo = theta0 + np.mod(lo - theta0, two_pi)
    k0 = np.floor((lo - theta0) / delta).astype(np.int64)
    k1 = np.floor((lo + span - theta0) / delta).astype(np.int64)
    n = k1 - k0 + 1
    e = np.repeat(np.arange(len(p)), n)
    k = np.repeat(k0, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    a0 = theta0 + k * delta
    alpha = np.maximum(lo[e], a0)
    beta = np.minimum(lo[e] + span[e], a0 + delta)
    ok = beta - alpha > 1e-15
    e, k, alpha, beta, a0 = e[ok], k[ok], alpha[ok], beta[ok], a0[ok]
    return {
        "sample": sid[e],
        "col": np.mod(k, width),
        "t_alpha": alpha - a0,
        "t_beta": beta - a0,
        "alpha": alpha,
        "beta": beta,
        "p": p[e],
        "q": q[e],
        "sign": sign[e],
    }


def _gt_radius(pairs: dict[str, np.ndarray], ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
    """Distance from the camera to each pair's GT edge line along the unit direction ``(ux, uy)``."""
    p, q = pairs["p"], pairs["q"]
    return _cross(p[:, 0], p[:, 1], q[:, 0], q[:, 1]) / _cross(ux, uy, q[:, 0] - p[:, 0], q[:, 1] - p[:, 1])


def _min_line_area(
    rays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    r1a: np.ndarray,
    r1b: np.ndarray,
    r2a: np.ndarray,
    r2b: np.ndarray,
) -> np.ndarray:
    """Area between the camera and the nearer of two lines between two rays ``a`` and ``b``.

    ``rays = (ux_a, uy_a, ux_b, uy_b, sin(b - a))``; each line is given by its distances
    ``r(a), r(b)`` along the two rays. Two lines cross at most once, so the nearer one
    switches at most once (at the crossing point ``x``: two triangles).
    """
    uxa, uya, uxb, uyb, sin_ab = rays
    lo_a, lo_b = np.minimum(r1a, r2a), np.minimum(r1b, r2b)
    area = 0.5 * lo_a * lo_b * sin_ab  # right when one line is nearer throughout
    i = np.flatnonzero((r1a - r2a) * (r1b - r2b) < 0)
    if len(i):
        uxa, uya, uxb, uyb = uxa[i], uya[i], uxb[i], uyb[i]
        a1x, a1y, b1x, b1y = r1a[i] * uxa, r1a[i] * uya, r1b[i] * uxb, r1b[i] * uyb
        a2x, a2y, b2x, b2y = r2a[i] * uxa, r2a[i] * uya, r2b[i] * uxb, r2b[i] * uyb
        d1x, d1y, d2x, d2y = b1x - a1x, b1y - a1y, b2x - a2x, b2y - a2y
        t = np.clip(_cross(a2x - a1x, a2y - a1y, d2x, d2y) / _cross(d1x, d1y, d2x, d2y), 0.0, 1.0)
        xx, xy = a1x + t * d1x, a1y + t * d1y
        la, lb = lo_a[i], lo_b[i]
        area[i] = 0.5 * (_cross(la * uxa, la * uya, xx, xy) + _cross(xx, xy, lb * uxb, lb * uyb))
    return area


def wedge_intersection_areas(
    depth_a: np.ndarray, depth_b: np.ndarray, gt_polygons: list[np.ndarray | shapely.Geometry], width: int
) -> np.ndarray:
    """Area of each predicted wedge triangle inside the ground-truth polygon.

    The predicted polygon with per-column depths ``depth`` ``(N, W)`` (finite, > 0) is the
    union of the triangles ``(camera, p_c, p_{c+1})``. This returns, for every sample and
    wedge ``c`` and for the four choices of which depth array gives column ``c`` and which
    gives column ``c + 1``, the area of that triangle inside the GT polygon:
    ``out[n, c, i, j]`` uses ``(depth_a, depth_b)[i]`` at column ``c`` and ``[j]`` at ``c + 1``.

    Each GT entry is an ``(M, 2)`` simple polygon (any orientation) or a valid shapely
    (multi)polygon, holes allowed. Exact, star-shaped or not: by Green's theorem the area
    inside the GT along each ray is a signed sum over the GT edges it crosses (exits +,
    entries -), and within a wedge the triangle's far side and each GT edge are straight.
    """
    da = np.asarray(depth_a, dtype=np.float64)
    db = np.asarray(depth_b, dtype=np.float64)
    n, w = da.shape
    out = np.zeros((n, w, 2, 2))
    pairs = _edge_pairs([_oriented_rings(g) for g in gt_polygons], w)
    if len(pairs["col"]) == 0:
        return out
    s, c = pairs["sample"], pairs["col"]
    c1 = np.mod(c + 1, w)
    alpha, beta, ta, tb = pairs["alpha"], pairs["beta"], pairs["t_alpha"], pairs["t_beta"]
    rays = (-np.sin(alpha), np.cos(alpha), -np.sin(beta), np.cos(beta), np.sin(beta - alpha))
    r2a, r2b = _gt_radius(pairs, rays[0], rays[1]), _gt_radius(pairs, rays[2], rays[3])
    step = 2 * np.pi / w
    sin_step = np.sin(step)
    # the predicted wedge side runs from (r_c at t = 0) to (r_c1 at t = step); along the ray at
    # t its distance is r_c r_c1 sin(step) / (r_c1 sin(step - t) + r_c sin t)
    sa0, sa1, sb0, sb1 = np.sin(step - ta), np.sin(ta), np.sin(step - tb), np.sin(tb)
    flat = s * w + c
    depths = (da, db)
    for i in range(2):
        ra = depths[i][s, c]
        for j in range(2):
            rb = depths[j][s, c1]
            num = ra * rb * sin_step
            r1a = num / (rb * sa0 + ra * sa1)
            r1b = num / (rb * sb0 + ra * sb1)
            area = pairs["sign"] * _min_line_area(rays, r1a, r1b, r2a, r2b)
            out[:, :, i, j] = np.bincount(flat, weights=area, minlength=n * w).reshape(n, w)
    return out


# --------------------------------------------------------------------------------------
# Scoring many policies at once
# --------------------------------------------------------------------------------------
def _check_grid(grid: np.ndarray | list[float] | None, default: np.ndarray, name: str) -> np.ndarray:
    g = np.asarray(default if grid is None else grid, dtype=np.float64).ravel()
    if g.size == 0:
        raise ValueError(f"{name} is empty")
    if np.any(np.isnan(g)) or np.any(g < 0):
        raise ValueError(f"{name} must hold non-negative thresholds (metres)")
    return np.unique(g)  # sorted ascending, duplicates dropped


def _suffix_sum_2d(hist: np.ndarray) -> np.ndarray:
    """``S[..., a, b] = sum over a' >= a, b' >= b of hist[..., a', b']``."""
    return np.flip(np.cumsum(np.cumsum(np.flip(hist, (-2, -1)), axis=-2), axis=-1), (-2, -1))


class PolicyScorer:
    """Scores merge thresholds on a :class:`PredictionSet` for one objective and mode.

    Per-column quantities are computed once here: ``U``, the initial stage's estimated
    distance ``d_init`` (unclipped, as :class:`MergePolicy` sees it) and, for the depth
    objectives, the error change ``err_ref - err_init`` of each valid column (errors of
    depths clipped to ``max_depth_m``, as in :mod:`u2rle.metrics`). Objectives:

    - ``"depth_err_mean"``: pooled mean ``|d_pred - d_gt|`` over all valid columns;
    - ``"far_depth_err"``: the same over valid columns with ground-truth depth ``>= far_depth_m`` (5 m);
    - ``"iou2d"``: mean per-sample 2D IoU over samples with a usable GT polygon.

    Modes ``"distance"`` / ``"uncertainty"`` drop the other condition (its threshold is
    then ignored). ``refine_weight`` scores blended merges (:func:`blend_floor_lat`): a
    merged column's distance is ``w d_ref + (1 - w) d_init`` (clipped distances).
    """

    def __init__(
        self,
        pset: PredictionSet,
        objective: str = "depth_err_mean",
        mode: str = "u2rle",
        max_depth_m: float = MAX_DEPTH_M,
        far_depth_m: float = FAR_DEPTH_M,
        refine_weight: float = 1.0,
    ) -> None:
        obj = get_objective(objective, "merge search", allowed=merge_objectives())
        w = self.refine_weight = _check_weight(refine_weight, "refine_weight")
        if mode not in SEARCH_MODES:
            raise ValueError(f"search mode must be one of {SEARCH_MODES}, got {mode!r}")
        if pset.ref_floor_lat is None:
            raise ValueError("policy search needs a PredictionSet with refinement outputs")
        self.objective, self.mode = objective, mode
        self.higher_is_better = obj.higher_is_better
        self.max_depth_m, self.far_depth_m = float(max_depth_m), float(far_depth_m)
        h = pset.camera_height_m[:, None]
        d_raw = geometry.floor_lat_to_depth(pset.init_floor_lat, h)  # unclipped: what MergePolicy compares
        d_init = clip_depth(d_raw, self.max_depth_m)  # clipped: what the metrics score
        # the merge keys; a dropped condition always holds (an infinite key beats every threshold)
        u = uncertainty_m(pset.init_floor_lat, pset.init_sigma_lat, pset.camera_height_m)
        if mode == "distance":
            u = np.full_like(u, np.inf)
        elif mode == "uncertainty":
            d_raw = np.full_like(d_raw, np.inf)
        d_ref = clip_depth(geometry.floor_lat_to_depth(pset.ref_floor_lat, h), self.max_depth_m)
        if w < 1.0:  # what a merged column's distance is, clipped again as the metrics clip it
            d_ref = clip_depth(w * d_ref + (1.0 - w) * d_init, self.max_depth_m)
        self.n_samples = len(pset)
        if objective in ("depth_err_mean", "far_depth_err"):
            cols = _valid_columns(pset.gt_depth_m, pset.valid)
            if objective == "far_depth_err":
                cols &= pset.gt_depth_m >= self.far_depth_m
            gt = pset.gt_depth_m[cols]
            e_init = np.abs(d_init[cols] - gt)
            self._u, self._d = u[cols], d_raw[cols]
            self._delta = np.abs(d_ref[cols] - gt) - e_init
            self._base = float(e_init.sum())
            self.n_columns = int(cols.sum())
        else:
            self._init_iou_tables(pset, u, d_raw, d_init, d_ref)

    def _init_iou_tables(
        self, pset: PredictionSet, u: np.ndarray, d_raw: np.ndarray, d_init: np.ndarray, d_ref: np.ndarray
    ) -> None:
        good, gt_area, gt_geoms = [], [], []
        for poly in pset.gt_polygons:
            geom, _ = _to_geometry(poly)  # as the evaluator sees it (repaired if needed)
            good.append(geom is not None)
            gt_area.append(geom.area if geom is not None else 0.0)
            gt_geoms.append(geom)
        good = np.asarray(good, dtype=bool)
        self.n_failed_gt = int((~good).sum())
        idx = np.flatnonzero(good)
        self.n_columns = int(len(idx) * pset.width)
        self._gt_area = np.asarray(gt_area)[idx]
        w = pset.width
        inter = np.zeros((len(idx), w, 2, 2))
        chunk = max(1, 200_000 // w)
        for s in range(0, len(idx), chunk):
            sel = idx[s : s + chunk]
            inter[s : s + chunk] = wedge_intersection_areas(
                d_init[sel], d_ref[sel], [gt_geoms[i] for i in sel], w
            )
        da, dr = d_init[idx], d_ref[idx]
        da1, dr1 = np.roll(da, -1, axis=1), np.roll(dr, -1, axis=1)
        hs = 0.5 * np.sin(2 * np.pi / w)  # wedge triangle area = hs * r_c * r_c1
        # wedge value = f00 + (f10 - f00)[c merged] + (f01 - f00)[c+1 merged] + (f11 - f10 - f01 + f00)[both]
        f = inter
        f00, f10, f01, f11 = f[..., 0, 0], f[..., 1, 0], f[..., 0, 1], f[..., 1, 1]
        terms = [
            (f00.sum(axis=1), f10 - f00, f01 - f00, f11 - f10 - f01 + f00),
            (
                (hs * da * da1).sum(axis=1),
                hs * (dr - da) * da1,
                hs * da * (dr1 - da1),
                hs * (dr - da) * (dr1 - da1),
            ),
        ]
        self._iou_terms = terms
        uu, dd = u[idx], d_raw[idx]
        self._iou_keys = (uu, dd, np.roll(uu, -1, axis=1), np.roll(dd, -1, axis=1))

    # ----------------------------------------------------------------------------------
    def table(self, u_grid: np.ndarray | list[float], d_grid: np.ndarray | list[float]) -> np.ndarray:
        """Objective for every ``(u_grid[j], d_grid[k])``: ``(len(u_grid), len(d_grid))``.

        Grids must be sorted ascending (:func:`search_policy` sorts them).
        """
        ug = np.asarray(u_grid, dtype=np.float64).ravel()
        dg = np.asarray(d_grid, dtype=np.float64).ravel()
        if np.any(np.diff(ug) <= 0) or np.any(np.diff(dg) <= 0):
            raise ValueError("threshold grids must be strictly increasing")
        nu, nd = len(ug), len(dg)
        if self.objective == "iou2d":
            return self._iou_table(ug, dg)
        if self.n_columns == 0:
            return np.full((nu, nd), math.nan)
        # a column merges for u_grid[j] iff U > u_grid[j] iff j < iu (and likewise for d)
        iu = np.searchsorted(ug, self._u, side="left")
        idd = np.searchsorted(dg, self._d, side="left")
        hist = np.bincount(iu * (nd + 1) + idd, weights=self._delta, minlength=(nu + 1) * (nd + 1))
        gain = _suffix_sum_2d(hist.reshape(nu + 1, nd + 1))[1:, 1:]
        return (self._base + gain) / self.n_columns

    def _iou_table(self, ug: np.ndarray, dg: np.ndarray) -> np.ndarray:
        nu, nd = len(ug), len(dg)
        n = len(self._gt_area)
        if n == 0:
            return np.full((nu, nd), math.nan)
        u0, d0, u1, d1 = self._iou_keys
        iu0, id0 = np.searchsorted(ug, u0, side="left"), np.searchsorted(dg, d0, side="left")
        iu1, id1 = np.searchsorted(ug, u1, side="left"), np.searchsorted(dg, d1, side="left")
        cells = (nu + 1) * (nd + 1)
        keys = (
            iu0 * (nd + 1) + id0,
            iu1 * (nd + 1) + id1,
            np.minimum(iu0, iu1) * (nd + 1) + np.minimum(id0, id1),
        )
        total = np.zeros((nu, nd))
        chunk = max(1, 4_000_000 // cells)
        for s in range(0, n, chunk):
            sl = slice(s, min(n, s + chunk))
            m = sl.stop - sl.start
            offs = (np.arange(m) * cells)[:, None]
            idx = np.concatenate([(k[sl] + offs).ravel() for k in keys])
            vals = []
            for base, t_c, t_c1, t_both in self._iou_terms:
                wts = np.concatenate([t[sl].ravel() for t in (t_c, t_c1, t_both)])
                hist = np.bincount(idx, weights=wts, minlength=m * cells).reshape(m, nu + 1, nd + 1)
                vals.append(base[sl, None, None] + _suffix_sum_2d(hist)[:, 1:, 1:])
            inter, area = vals
            union = area + self._gt_area[sl, None, None] - inter
            total += np.clip(np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0), 0, 1).sum(0)
        return total / n

    def score(self, u_threshold: float, distance_threshold: float) -> float:
        """The objective of one policy (any non-negative thresholds, not just grid values)."""
        return float(self.table([float(u_threshold)], [float(distance_threshold)])[0, 0])

    def baselines(self) -> dict[str, float]:
        """Scores of never merging, always merging, and the paper's default policy (0.2 m, 5 m)."""
        return {
            "initial": self.score(math.inf, math.inf),  # U > inf never holds
            "refine": float(self.table([-math.inf], [-math.inf])[0, 0]),  # always holds
            "paper_default": self.score(DEFAULT_U_THRESHOLD_M, DEFAULT_DISTANCE_THRESHOLD_M),
        }


# --------------------------------------------------------------------------------------
# Results and the search
# --------------------------------------------------------------------------------------
def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return None if math.isnan(x) else (("inf" if x > 0 else "-inf") if math.isinf(x) else x)
    if isinstance(x, np.integer):
        return int(x)
    return x


@dataclass(frozen=True, eq=False)
class PolicySearchResult:
    """The best policy of a search and the whole score table (for a heatmap).

    ``table[j, k]`` is the objective at ``(u_grid[j], d_grid[k])``; ``None`` for searches
    that are not on a grid (Optuna), which list their ``trials`` instead.
    """

    policy: MergePolicy
    score: float
    table: np.ndarray | None
    u_grid: np.ndarray | None
    d_grid: np.ndarray | None
    objective: str
    higher_is_better: bool
    method: str = "grid"
    baselines: dict[str, float] = field(default_factory=dict)
    trials: tuple[tuple[float, float, float], ...] = ()
    info: dict[str, Any] = field(default_factory=dict)
    fixed: dict[str, float | None] = field(default_factory=lambda: {"u_threshold": None, "distance_threshold": None})

    def merge_search_dict(self) -> dict[str, Any]:
        """The ``merge_search.json`` artifact: the whole validation table and the choice.

        ``scores[j][k]`` is the objective at ``(u_grid[j], d_grid[k])``; ``chosen`` is the
        best cell among those ``fixed`` allows.
        """
        if self.table is None:
            raise ValueError("merge_search.json needs a grid search (this result has no table)")
        return _jsonable({
            "objective": self.objective,
            "higher_is_better": self.higher_is_better,
            "mode": self.policy.mode,
            "split": "val",
            "u_grid": self.u_grid,
            "d_grid": self.d_grid,
            "scores": self.table,
            "fixed": dict(self.fixed),
            "chosen": {"u_threshold": self.policy.u_threshold, "distance_threshold": self.policy.distance_threshold,
                       "refine_weight": self.policy.refine_weight, "score": self.score},
            "baselines": self.baselines,
        })

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> null, inf -> "inf")."""
        return _jsonable(
            {
                "policy": self.policy.to_dict(),
                "score": self.score,
                "objective": self.objective,
                "higher_is_better": self.higher_is_better,
                "method": self.method,
                "u_grid": self.u_grid,
                "d_grid": self.d_grid,
                "table": self.table,
                "baselines": self.baselines,
                "trials": [list(t) for t in self.trials],
                "info": self.info,
                "fixed": self.fixed,
            }
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicySearchResult:
        def arr(v: Any) -> np.ndarray | None:
            return None if v is None else np.array(v, dtype=np.float64)  # null -> nan

        return cls(
            policy=MergePolicy.from_dict(d["policy"]),
            score=math.nan if d["score"] is None else float(d["score"]),
            table=arr(d.get("table")),
            u_grid=arr(d.get("u_grid")),
            d_grid=arr(d.get("d_grid")),
            objective=d["objective"],
            higher_is_better=bool(d["higher_is_better"]),
            method=d.get("method", "grid"),
            baselines={k: (math.nan if v is None else float(v)) for k, v in d.get("baselines", {}).items()},
            trials=tuple(tuple(t) for t in d.get("trials", [])),
            info=d.get("info", {}),
            fixed=d.get("fixed") or {"u_threshold": None, "distance_threshold": None},
        )

    @classmethod
    def load(cls, path: str | Path) -> PolicySearchResult:
        return cls.from_dict(json.loads(Path(path).read_text()))


def best_cell(table: np.ndarray, higher_is_better: bool, allowed: np.ndarray | None = None) -> tuple[int, int]:
    """Index of the best finite cell among ``allowed`` (all by default).

    Ties go to the smallest ``u`` then the smallest ``d``; when no allowed cell is finite,
    the first allowed cell.
    """
    ok = np.ones(table.shape, dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
    if not ok.any():
        raise ValueError("no allowed cell in the threshold table")
    finite = ok & np.isfinite(table)
    if not finite.any():
        return divmod(int(np.flatnonzero(ok)[0]), table.shape[1])
    t = np.where(finite, table, -np.inf if higher_is_better else np.inf)
    flat = int(np.argmax(t) if higher_is_better else np.argmin(t))
    return divmod(flat, table.shape[1])


def _with_value(grid: np.ndarray, value: float | None) -> np.ndarray:
    if value is None:
        return grid
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"a fixed merge threshold must be a finite number >= 0 (metres), got {value!r}")
    return np.unique(np.append(grid, v))


def search_policy(
    pset: PredictionSet,
    objective: str = "depth_err_mean",
    u_grid: np.ndarray | list[float] | None = None,
    d_grid: np.ndarray | list[float] | None = None,
    mode: str = "u2rle",
    max_depth_m: float = MAX_DEPTH_M,
    fixed_u: float | None = None,
    fixed_d: float | None = None,
    heads: str = "floor",
    refine_weight: float = 1.0,
) -> PolicySearchResult:
    """Grid search of the merge thresholds on cached predictions (no retraining).

    Args:
        pset: predictions of both stages with ground truth (the validation split).
        objective: a merge objective of :mod:`u2rle.objectives` (``"depth_err_mean"``,
            ``"far_depth_err"``, ``"iou2d"``); its direction comes from the registry.
        u_grid, d_grid: thresholds in metres (defaults :data:`DEFAULT_U_GRID`,
            :data:`DEFAULT_D_GRID`); sorted and de-duplicated here. In mode
            ``"distance"`` the uncertainty grid is ignored and set to ``[0]``; in mode
            ``"uncertainty"`` the distance grid likewise.
        mode: ``"u2rle"``, ``"distance"`` or ``"uncertainty"``.
        fixed_u, fixed_d: thresholds the caller fixes (sampled by a sweep, or set in a
            config). The search then picks the best cell *given* them: only the row
            (column) of the fixed value is allowed, a value not on the grid is added to
            it, and both fixed means no search. A fixed threshold that the mode ignores
            is dropped.
        heads: recorded in the chosen policy (what a merged column takes).
        refine_weight: the blend of a merged column (:class:`MergePolicy`), fixed for
            this search (:func:`u2rle.selection.search_merge_policy` searches it).

    Returns:
        :class:`PolicySearchResult` with the chosen policy (ties: smallest thresholds),
        its score, the full table, the baselines (never / always merge, paper default)
        and ``fixed``; :meth:`PolicySearchResult.merge_search_dict` is the artifact.
    """
    if mode == "distance":
        fixed_u = None
    elif mode == "uncertainty":
        fixed_d = None
    ug = _with_value(_check_grid(u_grid, DEFAULT_U_GRID, "u_grid"), fixed_u)
    dg = _with_value(_check_grid(d_grid, DEFAULT_D_GRID, "d_grid"), fixed_d)
    if mode == "distance":
        ug = np.zeros(1)
    elif mode == "uncertainty":
        dg = np.zeros(1)
    scorer = PolicyScorer(pset, objective, mode, max_depth_m=max_depth_m, refine_weight=refine_weight)
    table = scorer.table(ug, dg)
    allowed = np.ones(table.shape, dtype=bool)
    if fixed_u is not None:
        allowed &= (ug == float(fixed_u))[:, None]
    if fixed_d is not None:
        allowed &= (dg == float(fixed_d))[None, :]
    j, k = best_cell(table, scorer.higher_is_better, allowed)
    policy = MergePolicy(u_threshold=float(ug[j]), distance_threshold=float(dg[k]), mode=mode, heads=heads,
                         refine_weight=scorer.refine_weight)
    info = {"n_samples": scorer.n_samples, "n_columns": scorer.n_columns, "max_depth_m": max_depth_m}
    if objective == "iou2d":
        info["n_gt_unusable"] = scorer.n_failed_gt  # left out of the IoU mean, as in the evaluator
    if objective == "far_depth_err":
        info["far_depth_m"] = scorer.far_depth_m
    return PolicySearchResult(
        policy=policy,
        score=float(table[j, k]),
        table=table,
        u_grid=ug,
        d_grid=dg,
        objective=objective,
        higher_is_better=scorer.higher_is_better,
        baselines=scorer.baselines(),
        info=info,
        fixed={"u_threshold": None if fixed_u is None else float(fixed_u),
               "distance_threshold": None if fixed_d is None else float(fixed_d)},
    )
