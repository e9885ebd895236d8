"""A floor plan from a per-column layout: a few corners and straight walls, any angles.

    from u2rle.floorplan import floor_plan
    plan = floor_plan(floor_lat, camera_height_m, corner=corner, ceil_lat=ceil_lat)
    plan.vertices_m            # (K, 2) counter-clockwise, metres, camera at the origin
    plan.to_json()             # what ``u2rle predict`` writes under "floor_plan"

A prediction has one floor point per image column (1024 points at 1024 px); a person
wants a handful of corners. :func:`floor_plan` turns the per-column floor boundary
``(W,)`` and the corner head's per-column corner-ness ``(W,)`` into a simple polygon:

1. **Candidate breaks.** Peaks of the corner head (local maxima above
   ``corner_threshold``, at least ``peak_radius`` columns apart) are candidate corners;
   a step in depth between two neighbouring columns (a nearer wall hiding a farther one)
   is an occlusion break.
2. **Walls between breaks.** The columns between two breaks are one wall: a straight line
   fitted by weighted total least squares to their floor points (the columns next to a
   corner, ``corner_margin``, are left out: predictions round corners off). The weight
   ``1 / (d^2 + h^2)^2`` is the inverse variance of a floor point when the boundary's
   error is a constant angle, so near points count more than far ones.
3. **Split and merge** (Douglas–Peucker style, with a tolerance in pixels): a wall whose
   fit misses one of its columns by more than ``tolerance_px`` (the latitude, in pixels
   of the ``W/2``-row panorama, between the boundary and where the line meets that
   column's ray) is split at the point farthest from its chord, so a corner the corner
   head missed is found; two neighbouring walls that one line fits within the same
   tolerance are merged, so a spurious peak goes away. Without a corner head the same
   loop starts from one break and splits its way to the corners.
4. **Corners.** Neighbouring wall lines are intersected. Where they do not meet near the
   break (nearly parallel walls, or an occlusion break), both lines are cut by the ray
   of the break instead, giving two vertices joined by a radial edge (``kind``
   ``"occlusion"`` at a depth step: the part of the room the camera does not see).

5. **How sure** (with a per-column ``sigma``): each edge's distance from the camera and
   its length get a one-sigma ±, the area a 68 % / 95 % interval (:mod:`u2rle.uncertainty`;
   the sigma scaled by a validation calibration, :mod:`u2rle.calibration`, when given).

Nothing assumes right angles. ``manhattan=True`` snaps only the walls that are within
``manhattan_tol_deg`` of a common pair of perpendicular axes (the axes are the
length-weighted mean of the wall directions modulo 90 degrees, and a wall is snapped only
when another wall also agrees with them); angled walls keep their fitted direction.
If the result is not a simple polygon around the camera, the plan falls back to a
Douglas–Peucker simplification of the per-column polygon (``method`` says which).

Frame and units: :mod:`u2rle.geometry` (metres, camera at the origin, the image centre
looks along +y, polygons counter-clockwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from u2rle import geometry
from u2rle.metrics import MAX_DEPTH_M, MIN_DEPTH_M, estimate_ceiling_height_m, iou_2d
from u2rle.uncertainty import Z_68, Z_95, PlanUncertainty, edge_lines, plan_uncertainty

if TYPE_CHECKING:  # pragma: no cover
    from u2rle.calibration import Calibration

__all__ = ["FloorPlanOptions", "FloorPlan", "floor_plan", "manhattan_axes"]

METHOD_LINES = "corners+lines"
METHOD_DP = "douglas-peucker"
_MIN_FIT_COLUMNS = 2  # a wall line needs at least two floor points
_MERGE_VERTEX_M = 1e-3  # vertices closer than this are one
_COLLINEAR_DEG = 0.5  # a vertex turning less than this between two walls is dropped
# a constructed corner lies within these factors of the boundary's depths beside it
MIN_VERTEX_DEPTH_RATIO = 0.7
MAX_VERTEX_DEPTH_RATIO = 1.3


@dataclass(frozen=True)
class FloorPlanOptions:
    """How a per-column layout becomes a floor plan (see the module docstring).

    Attributes:
        corner_threshold: smallest corner-head value of a candidate corner peak (the
            target is ``0.96 ** distance`` in columns, so 0.35 is ~25 columns away).
        peak_radius_frac: candidate peaks are local maxima over ``+- W * frac`` columns.
        corner_margin_frac: columns within ``max(1, W * frac)`` of a corner are left out
            of the wall fits.
        tolerance_px: largest latitude residual of a wall fit, in pixels of a
            ``W/2``-row panorama, before the wall is split (and the bound for merging).
        tolerance_rel: largest depth residual of a wall fit, as a fraction of the
            column's depth (both tolerances must hold).
        sigma_scale: with a per-column ``sigma`` (the initial stage's standard deviation
            of the floor latitude), a column's tolerances grow to ``sigma_scale`` sigma
            (in pixels, and as the relative depth error it means), so an uncertain
            boundary is fitted by fewer walls instead of being followed wiggle by wiggle.
        max_tolerance_px: the most ``sigma`` can widen the pixel tolerance to (and the
            relative one to its depth equivalent).
        jump_ratio: neighbouring columns whose depths differ by this factor (and by
            ``jump_min_m``) are an occlusion break.
        jump_min_m: see ``jump_ratio`` (metres).
        corner_slack_frac: a line intersection counts as the corner when its direction
            lies within ``max(3, W * frac)`` columns of the break.
        max_walls: the split loop stops at this many walls.
        manhattan: snap the walls that are near a common pair of perpendicular axes.
        manhattan_tol_deg: how near (degrees).
    """

    corner_threshold: float = 0.35
    peak_radius_frac: float = 1.0 / 128
    corner_margin_frac: float = 1.0 / 512
    tolerance_px: float = 1.0
    tolerance_rel: float = 0.02
    sigma_scale: float = 2.5
    max_tolerance_px: float = 4.0
    jump_ratio: float = 1.05
    jump_min_m: float = 0.10
    corner_slack_frac: float = 1.0 / 64
    max_walls: int = 64
    manhattan: bool = False
    manhattan_tol_deg: float = 7.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.corner_threshold <= 1.0:
            raise ValueError(f"corner_threshold must be in [0, 1], got {self.corner_threshold}")
        if not (self.tolerance_px > 0 and self.tolerance_rel > 0 and self.sigma_scale >= 0):
            raise ValueError(f"tolerances must be positive, got {self.tolerance_px} px, {self.tolerance_rel}")
        if not self.jump_ratio > 1.0:
            raise ValueError(f"jump_ratio must be > 1, got {self.jump_ratio}")
        if not 0.0 < self.manhattan_tol_deg < 45.0:
            raise ValueError(f"manhattan_tol_deg must be in (0, 45), got {self.manhattan_tol_deg}")
        if self.max_walls < 3:
            raise ValueError(f"max_walls must be at least 3, got {self.max_walls}")


@dataclass
class FloorPlan:
    """A simplified floor polygon with its measurements.

    Attributes:
        vertices_m: ``(K, 2)`` corners, counter-clockwise, metres, camera at the origin.
        edge_kinds: ``K`` kinds of the edge from vertex ``i`` to ``i + 1``: ``"wall"``, or
            ``"occlusion"`` (a radial edge at a depth step: where the camera's view of the
            floor ends behind a nearer wall).
        edge_manhattan: ``K`` flags: the edge's wall was snapped to the Manhattan axes.
        camera_height_m: the camera height used (metres).
        ceiling_height_m: floor-to-ceiling height from the ceiling boundary, ``nan``
            when there is none.
        method: ``"corners+lines"`` or ``"douglas-peucker"`` (the fallback).
        manhattan: whether snapping was asked for.
        width: the number of columns of the per-column layout.
        iou_to_columns: 2D IoU of this polygon with the per-column polygon it came from.
        uncertainty: the walls' and the area's ± (:mod:`u2rle.uncertainty`) when the plan
            was made with a ``sigma``, else ``None``.
    """

    vertices_m: np.ndarray
    edge_kinds: list[str]
    edge_manhattan: list[bool]
    camera_height_m: float
    ceiling_height_m: float
    method: str
    manhattan: bool
    width: int
    iou_to_columns: float = math.nan
    options: FloorPlanOptions = field(default_factory=FloorPlanOptions, repr=False)
    uncertainty: PlanUncertainty | None = field(default=None, repr=False)

    @property
    def n_corners(self) -> int:
        return len(self.vertices_m)

    @property
    def area_m2(self) -> float:
        return abs(geometry.polygon_area(self.vertices_m))

    @property
    def edge_lengths_m(self) -> np.ndarray:
        """``(K,)`` length of the edge from vertex ``i`` to ``i + 1``."""
        return np.linalg.norm(np.roll(self.vertices_m, -1, axis=0) - self.vertices_m, axis=1)

    @property
    def perimeter_m(self) -> float:
        return float(self.edge_lengths_m.sum())

    @property
    def vertex_columns(self) -> np.ndarray:
        """``(K,)`` continuous column coordinate of each vertex's direction, in ``[-0.5, W - 0.5)``."""
        cols = geometry.lon_to_col(geometry.xy_to_lon(self.vertices_m), self.width)
        return np.mod(cols + 0.5, self.width) - 0.5

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (the ``"floor_plan"`` key of ``u2rle predict``'s output).

        Each wall has ``distance_m`` (perpendicular distance of its line from the camera) and
        ``length_m``, with ``distance_sigma_m`` / ``length_sigma_m`` (one standard deviation,
        calibrated when the plan's uncertainty was); the room has ``area_m2`` with
        ``area_interval_m2`` (68 %: ``area -+ 1 sigma``) and ``area_interval_95_m2``. The sigmas
        are ``null`` for a plan made without a per-column sigma; ``"uncertainty"`` says how
        they were calibrated.
        """
        v = self.vertices_m
        k = len(v)
        nxt = np.roll(v, -1, axis=0)
        lengths = self.edge_lengths_m
        unc = self.uncertainty
        dist = unc.distance_m if unc is not None else np.abs(edge_lines(v)[2])

        def r4(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), 4)

        walls = []
        for i in range(k):
            d = nxt[i] - v[i]
            walls.append({
                "start": i,
                "end": (i + 1) % k,
                "length_m": round(float(lengths[i]), 4),
                "length_sigma_m": None if unc is None else r4(unc.length_sigma_m[i]),
                "distance_m": r4(dist[i]),
                "distance_sigma_m": None if unc is None else r4(unc.distance_sigma_m[i]),
                "direction_deg": round(float(np.degrees(np.arctan2(d[1], d[0]))), 3),
                "kind": self.edge_kinds[i],
                "manhattan": bool(self.edge_manhattan[i]),
            })
        ceil = self.ceiling_height_m
        out = {
            "vertices_m": [[round(float(x), 4), round(float(y), 4)] for x, y in v],
            "vertex_columns": [round(float(c), 3) for c in self.vertex_columns],
            "n_corners": k,
            "area_m2": round(self.area_m2, 4),
            "area_sigma_m2": None if unc is None else r4(unc.area_sigma_m2),
            "area_interval_m2": None if unc is None else [r4(x) for x in unc.area_interval_m2(Z_68)],
            "area_interval_95_m2": None if unc is None else [r4(x) for x in unc.area_interval_m2(Z_95)],
            "perimeter_m": round(self.perimeter_m, 4),
            "walls": walls,
            "ceiling_height_m": None if not math.isfinite(ceil) else round(float(ceil), 4),
            "camera_height_m": float(self.camera_height_m),
            "method": self.method,
            "manhattan": bool(self.manhattan),
            "iou_to_columns": None if not math.isfinite(self.iou_to_columns) else round(self.iou_to_columns, 5),
            "uncertainty": None if unc is None else {
                "calibration_scale": round(unc.scale, 4), "profile": unc.profile,
                "calibrated": bool(unc.calibration),
                "calibration": unc.calibration,
                "intervals": "one standard deviation (68.3 % if Gaussian); area_interval_95_m2: two",
                "model": "first order: column depth sigma = sigma_lat (d^2 + h^2) / h; a wall's columns err "
                         "together, walls independently (u2rle.uncertainty)"},
            "frame": "metres; camera at the origin; the image centre looks along +y; x = -sin(lon), "
                     "y = cos(lon); vertices counter-clockwise; edge i joins vertex i to vertex i+1",
        }
        return out


# --------------------------------------------------------------------------------------
# Breaks, walls and their lines
# --------------------------------------------------------------------------------------
@dataclass
class _Break:
    pos: float  # continuous column coordinate in [0, W)
    kind: str  # "corner" (corner head), "split" (residual), "jump" (depth step)
    strength: float  # corner-head value (jumps and splits: 1 / 0)


@dataclass
class _Line:
    """``n . p = o`` with ``n`` a unit normal pointing away from the camera (``o >= 0``)."""

    n: np.ndarray  # (2,)
    o: float
    centroid: np.ndarray  # (2,)
    extent_m: float  # length covered by the fitted points along the line

    @property
    def direction(self) -> np.ndarray:
        """Unit direction ``(-n_y, n_x)``: the normal turned by +90 degrees, counter-clockwise around the camera."""
        return np.array([-self.n[1], self.n[0]])


class _Columns:
    """The per-column layout: points, rays and weights, each ``(W, ...)``."""

    def __init__(self, floor_lat: np.ndarray, camera_height_m: float, opts: FloorPlanOptions,
                 sigma: np.ndarray | None = None) -> None:
        lat = np.asarray(floor_lat, dtype=np.float64).ravel()
        self.w = len(lat)
        self.h = float(camera_height_m)
        depth = geometry.floor_lat_to_depth(lat, self.h)
        # at or above the horizon: the farthest wall; below the nadir (lat < -pi/2): at the camera's feet
        depth = np.where(np.isfinite(depth), np.clip(depth, MIN_DEPTH_M, MAX_DEPTH_M), MAX_DEPTH_M)
        depth = np.where(lat <= -np.pi / 2, MIN_DEPTH_M, depth)
        self.depth = depth
        self.lat = geometry.depth_to_floor_lat(depth, self.h)  # consistent with the clipped depth
        self.rays = geometry.lon_to_dir(geometry.column_lons(self.w))  # (W, 2)
        self.points = depth[:, None] * self.rays  # (W, 2)
        self.weights = 1.0 / (depth**2 + self.h**2) ** 2
        self.px_per_rad = (self.w / 2) / np.pi
        # per-column tolerances (W,): latitude residual in pixels, depth residual relative to depth
        self.tol_px = np.full(self.w, opts.tolerance_px)
        self.tol_rel = np.full(self.w, opts.tolerance_rel)
        if sigma is not None:
            sig = np.nan_to_num(np.asarray(sigma, dtype=np.float64).ravel(), nan=0.0, posinf=0.0)
            # radians, at most max_tolerance_px: a very uncertain boundary is still followed roughly
            spread = np.minimum(opts.sigma_scale * np.abs(sig), opts.max_tolerance_px / self.px_per_rad)
            # d(depth) / depth = d(lat) (d / h + h / d) for d = h / tan(-lat)
            self.tol_px = np.maximum(self.tol_px, spread * self.px_per_rad)
            self.tol_rel = np.maximum(self.tol_rel, spread * (depth / self.h + self.h / depth))

    def ray(self, pos: float) -> np.ndarray:
        return geometry.lon_to_dir(geometry.col_to_lon(pos, self.w))

    def fit(self, idx: np.ndarray) -> _Line:
        """Weighted total-least-squares line through the points ``idx`` (``>= 2`` of them)."""
        p, wt = self.points[idx], self.weights[idx]
        c = (wt[:, None] * p).sum(0) / wt.sum()
        q = p - c
        cov = (wt[:, None, None] * q[:, :, None] * q[:, None, :]).sum(0)
        _, vecs = np.linalg.eigh(cov)
        d = vecs[:, 1]  # the principal direction
        n = np.array([d[1], -d[0]])
        o = float(n @ c)
        if o < 0:
            n, o = -n, -o
        along = q @ d
        return _Line(n, o, c, float(along.max() - along.min()) if len(along) else 0.0)

    def residuals(self, idx: np.ndarray, line: _Line) -> tuple[np.ndarray, np.ndarray]:
        """Signed residuals of columns ``idx`` against ``line``: ``(latitude in pixels, relative depth)``.

        Both compare the column's floor point with where the line meets the column's ray
        (``inf`` where the ray misses the line); the relative one is ``(t - d) / d``.
        """
        nu = self.rays[idx] @ line.n
        hit = nu > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(hit, line.o / np.where(hit, nu, 1.0), np.inf)
        t = np.minimum(t, MAX_DEPTH_M)
        lat_line = geometry.depth_to_floor_lat(t, self.h)
        px = np.where(hit, (self.lat[idx] - lat_line) * self.px_per_rad, np.inf)
        rel = np.where(hit, (t - self.depth[idx]) / self.depth[idx], np.inf)
        return px, rel


def _peaks(corner: np.ndarray, threshold: float, radius: int) -> list[tuple[float, float]]:
    """``[(sub-column position, value)]`` of the wrap-around local maxima of ``corner`` above ``threshold``."""
    w = len(corner)
    c = np.asarray(corner, dtype=np.float64)
    shifts = [np.roll(c, s) for s in range(-radius, radius + 1) if s != 0]
    is_max = (c >= threshold) & np.all([c >= s for s in shifts], axis=0)
    # plateaus: keep the first column of a run of equal maxima
    is_max &= ~(np.roll(is_max, 1) & (np.roll(c, 1) == c))
    out = []
    for i in np.flatnonzero(is_max):
        a, b, e = c[(i - 1) % w], c[i], c[(i + 1) % w]
        den = a - 2 * b + e
        off = 0.5 * (a - e) / den if den < -1e-12 else 0.0
        out.append((float((i + np.clip(off, -0.5, 0.5)) % w), float(b)))
    return out


def _jumps(cols: _Columns, ratio: float, min_m: float) -> list[float]:
    """Break positions ``c + 0.5`` between neighbouring columns with a depth step.

    A step is a depth ratio above ``ratio`` (and a difference above ``min_m``, and a log-ratio
    above the two columns' relative depth tolerances together) that is more than twice the
    log-ratio of both neighbouring pairs of columns.
    """
    d = cols.depth
    nxt = np.roll(d, -1)
    lr = np.abs(np.log(nxt / d))  # (W,) between column i and i + 1 (depths are clipped to > 0)
    # a step, not the steady growth of depth along a wall seen at a grazing angle
    isolated = lr > 2.0 * np.maximum(np.roll(lr, 1), np.roll(lr, -1))
    # and larger than the two columns' depth tolerances together (an uncertain boundary's steps are noise)
    step = (lr > np.maximum(math.log(ratio), cols.tol_rel + np.roll(cols.tol_rel, -1))) & (np.abs(nxt - d) > min_m)
    step &= isolated
    return [float(i) + 0.5 for i in np.flatnonzero(step)]


class _Builder:
    """The split-and-merge loop over breaks (see the module docstring)."""

    def __init__(self, cols: _Columns, opts: FloorPlanOptions) -> None:
        self.cols = cols
        self.opts = opts
        w = cols.w
        self.margin = max(1.0, w * opts.corner_margin_frac)
        self.slack = max(3.0, w * opts.corner_slack_frac)
        self._spans: dict[tuple, tuple[np.ndarray, _Line | None, bool, float]] = {}

    # -- segments ---------------------------------------------------------------
    def _margin(self, b: _Break) -> float:
        return 0.0 if b.kind == "jump" else self.margin

    def columns_between(self, a: _Break, b: _Break, same: bool = False) -> np.ndarray:
        """Fit columns strictly between breaks ``a`` and ``b`` (wrap-around), outside their margins."""
        w = self.cols.w
        start = a.pos + self._margin(a)
        end = (b.pos if b.pos > a.pos and not same else b.pos + w) - self._margin(b)
        lo, hi = math.floor(start) + 1, math.ceil(end) - 1
        idx = np.arange(lo, hi + 1)
        idx = idx[(idx > start) & (idx < end)]
        return np.mod(idx, w)

    def segments(self, breaks: list[_Break]) -> list[np.ndarray]:
        """Segment ``k`` runs from break ``k`` to break ``k + 1``."""
        n = len(breaks)
        return [self.columns_between(breaks[k], breaks[(k + 1) % n], same=(n == 1)) for k in range(n)]

    def span(self, a: _Break, b: _Break, same: bool = False) -> tuple[np.ndarray, _Line | None, bool, float]:
        """``(columns, their line or None if too few, within tolerance, worst ratio)`` from ``a`` to ``b``
        (cached: the loop asks for the same spans again and again)."""
        key = (a.pos, a.kind, b.pos, b.kind, same)
        if key not in self._spans:
            idx = self.columns_between(a, b, same)
            if len(idx) < _MIN_FIT_COLUMNS:
                self._spans[key] = (idx, None, False, math.inf)
            else:
                line = self.cols.fit(idx)
                self._spans[key] = (idx, line, *self.tolerance_ok(idx, line))
        return self._spans[key]

    def tolerance_ok(self, idx: np.ndarray, line: _Line) -> tuple[bool, float]:
        """Whether the line fits every column of ``idx`` within both of its tolerances;
        returns ``(ok, the worst ratio residual / tolerance)``."""
        if not len(idx):
            return True, 0.0
        px, rel = self.cols.residuals(idx, line)
        worst = float(max(np.abs(px / self.cols.tol_px[idx]).max(), np.abs(rel / self.cols.tol_rel[idx]).max()))
        return worst <= 1.0, worst

    # -- the loop ---------------------------------------------------------------
    def run(self, breaks: list[_Break]) -> tuple[list[_Break], list[_Line]]:
        cols = self.cols
        if not breaks:
            breaks = [_Break(float(np.argmax(cols.depth)), "split", 0.0)]
        breaks = sorted(breaks, key=lambda b: b.pos)
        for _ in range(4 * self.opts.max_walls + 4 * len(breaks)):
            n = len(breaks)
            spans = [self.span(breaks[k], breaks[(k + 1) % n], same=(n == 1)) for k in range(n)]
            segs = [sp[0] for sp in spans]
            # 1. a wall too short to fit: drop the weaker of its two breaks
            short = [k for k, sp in enumerate(spans) if sp[1] is None]
            if short and n > 1:
                k = short[0]
                a, b = k, (k + 1) % n
                drop = a if self._rank(breaks[a]) < self._rank(breaks[b]) else b
                breaks.pop(drop)
                continue
            lines = [sp[1] for sp in spans]
            # 2. split the worst wall that misses its tolerance
            worst_k, worst_r = -1, 1.0
            if n < self.opts.max_walls:
                for k, (seg, _, ok, r) in enumerate(spans):
                    if not ok and r > worst_r and self._split_at(breaks, k, seg) is not None:
                        worst_k, worst_r = k, r
            if worst_k >= 0:
                pos = self._split_at(breaks, worst_k, segs[worst_k])
                breaks.append(_Break(float(pos), "split", 0.0))
                breaks.sort(key=lambda b: b.pos)
                continue
            # 3. merge the pair of walls that one line fits best
            if n > 3:
                best, best_r = -1, math.inf
                for k in range(n):
                    _, line, ok, r = self.span(breaks[(k - 1) % n], breaks[(k + 1) % n])
                    if line is not None and ok and r < best_r:
                        best, best_r = k, r
                if best >= 0:
                    breaks.pop(best)
                    continue
            return breaks, lines
        return breaks, [cols.fit(s) for s in self.segments(breaks)]

    @staticmethod
    def _rank(b: _Break) -> float:
        return {"jump": 2.0, "corner": 1.0}.get(b.kind, 0.0) + b.strength

    def _split_at(self, breaks: list[_Break], k: int, idx: np.ndarray) -> int | None:
        """The column to split wall ``k`` at (farthest from its chord), or ``None`` if too short."""
        need = _MIN_FIT_COLUMNS + int(math.ceil(self.margin))
        if len(idx) < 2 * need + 1:
            return None
        pts = self.cols.points[idx]
        if len(breaks) == 1:  # the whole loop: the point farthest from the break's own point
            anchor = self.cols.points[int(round(breaks[0].pos)) % self.cols.w]
            dist = np.linalg.norm(pts - anchor, axis=1)
        else:
            a, b = pts[0], pts[-1]
            e = b - a
            ln = np.linalg.norm(e)
            dist = np.abs(geometry._cross2(e, pts - a)) / ln if ln > 1e-12 else np.linalg.norm(pts - a, axis=1)
        dist[:need] = -1.0
        dist[-need:] = -1.0
        j = int(np.argmax(dist))
        return int(idx[j]) if dist[j] > 0 else None


# --------------------------------------------------------------------------------------
# Manhattan axes
# --------------------------------------------------------------------------------------
def manhattan_axes(directions: np.ndarray, weights: np.ndarray, tol_deg: float) -> tuple[float, np.ndarray]:
    """The dominant pair of perpendicular axes of some walls, and which walls agree with it.

    Args:
        directions: ``(K, 2)`` wall directions (any length, any sign).
        weights: ``(K,)`` wall lengths (metres).
        tol_deg: a wall agrees when its direction is within this angle of an axis.

    Returns:
        ``(axis angle in radians in [0, pi/2), (K,) bool agreement)``. The axis is the
        weighted circular mean of ``4 * angle``, re-estimated twice from the agreeing walls.
    """
    ang = np.arctan2(directions[:, 1], directions[:, 0])
    wts = np.asarray(weights, dtype=np.float64)
    use = np.ones(len(ang), bool)
    axis = 0.0
    for _ in range(3):
        if not use.any():
            break
        s, c = (wts[use] * np.sin(4 * ang[use])).sum(), (wts[use] * np.cos(4 * ang[use])).sum()
        axis = float(np.mod(np.arctan2(s, c) / 4, np.pi / 2))
        dev = np.abs((ang - axis + np.pi / 4) % (np.pi / 2) - np.pi / 4)
        use = dev <= np.radians(tol_deg)
    return axis, use


def _snap(lines: list[_Line], tol_deg: float) -> list[bool]:
    """Rotate the lines near the dominant axes onto them (about their centroid); returns the flags."""
    if len(lines) < 2:
        return [False] * len(lines)
    dirs = np.array([ln.direction for ln in lines])
    lengths = np.array([max(ln.extent_m, 1e-6) for ln in lines])
    axis, agree = manhattan_axes(dirs, lengths, tol_deg)
    if agree.sum() < 2:  # one wall alone does not make a Manhattan frame
        return [False] * len(lines)
    flags = []
    for ln, ok in zip(lines, agree, strict=True):
        if ok:
            ang = math.atan2(ln.direction[1], ln.direction[0])
            k = round((ang - axis) / (np.pi / 2))
            a = axis + k * np.pi / 2
            d = np.array([math.cos(a), math.sin(a)])
            n = np.array([d[1], -d[0]])
            o = float(n @ ln.centroid)
            if o < 0:
                n, o = -n, -o
            ln.n, ln.o = n, o
        flags.append(bool(ok))
    return flags


# --------------------------------------------------------------------------------------
# Corners
# --------------------------------------------------------------------------------------
def _ray_hit(ray: np.ndarray, line: _Line) -> np.ndarray | None:
    nu = float(ray @ line.n)
    if nu <= 1e-9:
        return None
    t = line.o / nu
    return t * ray if 0 < t <= MAX_DEPTH_M else None


def _intersect(a: _Line, b: _Line) -> np.ndarray | None:
    det = a.n[0] * b.n[1] - a.n[1] * b.n[0]
    if abs(det) < 1e-9:
        return None
    x = (a.o * b.n[1] - b.o * a.n[1]) / det
    y = (a.n[0] * b.o - b.n[0] * a.o) / det
    return np.array([x, y])


def _plausible(p: np.ndarray | None, lo: float, hi: float) -> bool:
    """Whether a constructed vertex lies at a depth the boundary supports (no spikes)."""
    if p is None:
        return False
    r = float(np.linalg.norm(p))
    return MIN_VERTEX_DEPTH_RATIO * lo <= r <= MAX_VERTEX_DEPTH_RATIO * hi + 0.1


def _corner_vertices(builder: _Builder, brk: _Break, before: _Line, after: _Line,
                     idx_before: np.ndarray, idx_after: np.ndarray) -> tuple[list[np.ndarray], str]:
    """Vertices at one break ``[v]`` or ``[v_before, v_after]`` and the kind of the edge between two.

    A vertex must lie at a depth within ``MIN/MAX_VERTEX_DEPTH_RATIO`` of the boundary's
    depths beside the break; otherwise the boundary's own point on the break's ray is used.
    """
    cols = builder.cols
    d_pos = float(np.interp(brk.pos, np.arange(cols.w + 1), np.append(cols.depth, cols.depth[0])))
    d_before = float(cols.depth[idx_before[-1]]) if len(idx_before) else d_pos
    d_after = float(cols.depth[idx_after[0]]) if len(idx_after) else d_pos
    if brk.kind != "jump":
        x = _intersect(before, after)
        if x is not None:
            col = float(geometry.lon_to_col(geometry.xy_to_lon(x), cols.w))
            off = (col - brk.pos + cols.w / 2) % cols.w - cols.w / 2
            near = (d_pos, d_before, d_after)
            if abs(off) <= builder.slack and _plausible(x, min(near), max(near)):
                return [x], "wall"
    ray = cols.ray(brk.pos)
    va = _ray_hit(ray, before)
    vb = _ray_hit(ray, after)
    va = va if _plausible(va, d_before, d_before) else d_before * ray
    vb = vb if _plausible(vb, d_after, d_after) else d_after * ray
    if np.linalg.norm(va - vb) < _MERGE_VERTEX_M:
        return [0.5 * (va + vb)], "wall"
    return [va, vb], "occlusion" if brk.kind == "jump" else "wall"


def _clean(verts: list[np.ndarray], kinds: list[str], flags: list[bool]) -> tuple[np.ndarray, list[str], list[bool]]:
    """Drop repeated vertices and straight-through vertices between two walls, keeping edge attributes."""
    v = [np.asarray(p, dtype=np.float64) for p in verts]
    kinds, flags = list(kinds), list(flags)
    changed = True
    while changed and len(v) > 3:
        changed = False
        n = len(v)
        for i in range(n):
            j = (i + 1) % n
            if np.linalg.norm(v[j] - v[i]) < _MERGE_VERTEX_M:  # edge i is empty: drop vertex j
                kinds[i], flags[i] = kinds[j], flags[j]
                del v[j], kinds[j], flags[j]
                changed = True
                break
            p = (i - 1) % n
            e0, e1 = v[i] - v[p], v[j] - v[i]
            turn = abs(math.degrees(math.atan2(e0[0] * e1[1] - e0[1] * e1[0], float(e0 @ e1))))
            if turn < _COLLINEAR_DEG and kinds[p] == kinds[i] == "wall":
                del v[i], kinds[i], flags[i]  # edge p now runs to vertex j
                changed = True
                break
    return np.array(v), kinds, flags


def _valid(poly: np.ndarray) -> bool:
    if len(poly) < 3 or not np.all(np.isfinite(poly)):
        return False
    shape = shapely.Polygon(poly)
    return bool(shape.is_valid and shape.area > 1e-6 and shape.contains(shapely.Point(0.0, 0.0)))


def _douglas_peucker(cols: _Columns) -> np.ndarray:
    """The per-column polygon simplified by Douglas–Peucker (tolerance ~1 % of the median depth)."""
    poly = shapely.Polygon(cols.points)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        if not isinstance(poly, shapely.Polygon):
            poly = max(getattr(poly, "geoms", [poly]), key=lambda g: getattr(g, "area", 0.0))
    tol = 0.01 * float(np.median(cols.depth))
    out = poly.simplify(tol, preserve_topology=True)
    if isinstance(out, shapely.Polygon) and not out.is_empty:
        pts = np.asarray(out.exterior.coords)[:-1]
        if len(pts) >= 3:
            return geometry.clean_polygon(pts)
    return geometry.clean_polygon(cols.points)


# --------------------------------------------------------------------------------------
# The entry point
# --------------------------------------------------------------------------------------
def floor_plan(
    floor_lat: np.ndarray,
    camera_height_m: float,
    corner: np.ndarray | None = None,
    ceil_lat: np.ndarray | None = None,
    sigma: np.ndarray | None = None,
    options: FloorPlanOptions | None = None,
    calibration: Calibration | None = None,
    **overrides: Any,
) -> FloorPlan:
    """The floor plan of one per-column layout.

    Args:
        floor_lat: ``(W,)`` floor-boundary latitude per column (radians, negative).
        camera_height_m: camera height above the floor (metres).
        corner: ``(W,)`` the corner head's corner-ness per column in ``[0, 1]``, or ``None``
            (then the corners come from the split loop alone).
        ceil_lat: ``(W,)`` ceiling-boundary latitude per column, for the ceiling height.
        sigma: ``(W,)`` standard deviation of ``floor_lat`` (radians), e.g. the initial
            stage's; it widens the fit tolerances where the boundary is uncertain, and
            gives the plan its ± (``uncertainty``, :mod:`u2rle.uncertainty`).
        calibration: scales ``sigma`` for the ± (:class:`u2rle.calibration.Calibration`, by
            the profile of this boundary's median depth); ``None``: the raw sigma.
        options: the :class:`FloorPlanOptions`; ``overrides`` replace single fields
            (``floor_plan(..., manhattan=True)``).

    Returns:
        the :class:`FloorPlan`.

    Raises:
        ValueError: arrays of different lengths, fewer than 16 columns, or a
            non-positive camera height.
    """
    opts = replace(options or FloorPlanOptions(), **overrides)
    lat = np.asarray(floor_lat, dtype=np.float64).ravel()
    w = len(lat)
    if w < 16:
        raise ValueError(f"a floor plan needs at least 16 columns, got {w}")
    if not camera_height_m > 0:
        raise ValueError(f"camera height must be positive, got {camera_height_m}")
    for name, arr in (("corner", corner), ("ceil_lat", ceil_lat), ("sigma", sigma)):
        if arr is not None and np.asarray(arr).size != w:
            raise ValueError(f"{name} has {np.asarray(arr).size} columns, floor_lat has {w}")
    cols = _Columns(lat, camera_height_m, opts, sigma)
    ceiling = (estimate_ceiling_height_m(lat, np.asarray(ceil_lat, np.float64).ravel(), camera_height_m)
               if ceil_lat is not None else math.nan)

    breaks = [_Break(p, "jump", 1.0) for p in _jumps(cols, opts.jump_ratio, opts.jump_min_m)]
    if corner is not None:
        c = np.nan_to_num(np.asarray(corner, dtype=np.float64).ravel(), nan=0.0)
        radius = max(1, int(round(w * opts.peak_radius_frac)))
        builder_margin = max(1.0, w * opts.corner_margin_frac)
        for pos, val in _peaks(c, opts.corner_threshold, radius):
            # a jump already breaks the wall here: the peak is the occluding corner
            if all(abs((pos - b.pos + w / 2) % w - w / 2) > builder_margin + 0.5 for b in breaks):
                breaks.append(_Break(pos, "corner", val))
    builder = _Builder(cols, opts)
    breaks, lines = builder.run(breaks)
    segs = builder.segments(breaks)
    flags = _snap(lines, opts.manhattan_tol_deg) if opts.manhattan else [False] * len(lines)

    verts: list[np.ndarray] = []
    kinds: list[str] = []
    edge_flags: list[bool] = []
    n = len(breaks)
    for k in range(n):
        before, after = (k - 1) % n, k
        vs, kind = _corner_vertices(builder, breaks[k], lines[before], lines[after], segs[before], segs[after])
        if len(vs) == 2:
            verts += vs
            kinds += [kind, "wall"]
            edge_flags += [False, flags[after]]
        else:
            verts += vs
            kinds += ["wall"]
            edge_flags += [flags[after]]
    method = METHOD_LINES
    poly, kinds, edge_flags = _clean(verts, kinds, edge_flags) if len(verts) >= 3 else (np.zeros((0, 2)), [], [])
    if len(poly) >= 3 and geometry.polygon_area(poly) < 0:  # cannot happen for a camera inside; be safe
        poly, kinds, edge_flags = poly[::-1].copy(), kinds[::-1][1:] + kinds[::-1][:1], \
            edge_flags[::-1][1:] + edge_flags[::-1][:1]
    if not _valid(poly):
        method = METHOD_DP
        poly = _douglas_peucker(cols)
        kinds, edge_flags = ["wall"] * len(poly), [False] * len(poly)
    raw = cols.points
    plan = FloorPlan(
        vertices_m=poly,
        edge_kinds=kinds,
        edge_manhattan=edge_flags,
        camera_height_m=float(camera_height_m),
        ceiling_height_m=float(ceiling),
        method=method,
        manhattan=bool(opts.manhattan),
        width=w,
        iou_to_columns=float(iou_2d(poly, raw)),
        options=opts,
    )
    if sigma is not None:
        scale, profile, record = 1.0, "raw", {}
        if calibration is not None:
            from u2rle.calibration import median_depth_m  # the profile's own definition of a room's size

            scale, profile = calibration.scale_for(median_depth_m(lat, camera_height_m))
            record = calibration.summary(profile)
        plan.uncertainty = plan_uncertainty(plan, lat, np.asarray(sigma, np.float64).ravel(), camera_height_m,
                                            scale, profile, record)
    return plan
