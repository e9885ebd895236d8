"""How sure a floor plan is: each wall's distance and length with a ±, the room's area with an interval.

    from u2rle.uncertainty import plan_uncertainty
    unc = plan_uncertainty(plan, floor_lat, sigma_lat, camera_height_m, scale=1.3)
    unc.distance_sigma_m       # (K,) one per edge of plan.vertices_m, metres
    unc.area_interval_m2       # (lo, hi), the 68 % interval (area_m2 -+ 1 sigma)

The initial stage predicts per column the floor boundary's latitude ``mu`` and its
standard deviation ``sigma`` (radians, the image's v coordinate). This module carries
that sigma, to first order, to what a person reads on the floor plan
(:class:`u2rle.floorplan.FloorPlan`):

1. **Column depth.** ``d = h / tan(-lat)`` (:func:`u2rle.geometry.floor_lat_to_depth`), so
   ``|dd/dlat| = (d^2 + h^2) / h`` and a column's depth sigma is
   ``s = sigma (d^2 + h^2) / h`` (:func:`depth_sigma_m`). (The merge's ``U`` of
   :func:`u2rle.merge.uncertainty_m` is the paper's finite step ``|Proj(mu + sigma) -
   Proj(mu)|``; this is its derivative, symmetric in the sign of the error.)
2. **Wall distance.** Edge ``i`` lies on the line ``n . p = o`` (``n`` its outward unit
   normal, ``o`` its distance from the camera). Its columns are those whose ray falls
   between its two vertices. A column's depth error moves its floor point along its ray
   ``r``, i.e. the point's normal offset by ``(n . r) s``. The boundary errs smoothly
   (neighbouring columns err together), so the errors of one wall's columns are taken as
   **fully correlated**: the wall's distance sigma is the fit-weighted mean
   ``sigma_o = sum w (n . r) s / sum w``, with the wall fit's weights
   ``w = 1 / (d^2 + h^2)^2`` (:mod:`u2rle.floorplan`), not the ``1 / sqrt(n)`` of
   independent columns. Different walls err independently.
3. **Corners** move with the offsets of their two walls: the intersection of both lines
   (``dv / do = M^-1`` for ``M`` the rows ``n_a, n_b``); where the lines meet at less than
   :data:`MIN_CORNER_ANGLE_DEG` the vertex moves along its own ray instead, by
   ``r / (n . r)`` per wall (shared between the two). A radial occlusion edge passes
   through the camera and has no offset error of its own.
4. **Length** ``L_i = |v_{i+1} - v_i|``: ``dL_i = t_i . (dv_{i+1} - dv_i)``; **area** by
   the shoelace gradient ``dA = sum_i (dA/dv_i) . dv_i``. Variances add over the walls'
   independent offsets. The area interval is ``A -+ z sigma_A`` (``z = 1``: 68.3 %,
   ``z = 2``: 95.4 %), clipped at 0.

Everything is linear in sigma, so a calibration scale (:mod:`u2rle.calibration`) multiplies
every sigma here; ``scale=0`` (or a zero sigma) gives zero-width intervals.
Frame: :mod:`u2rle.geometry` (metres, camera at the origin, polygons counter-clockwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from u2rle import geometry
from u2rle.metrics import MAX_DEPTH_M, MIN_DEPTH_M

if TYPE_CHECKING:  # pragma: no cover
    from u2rle.floorplan import FloorPlan

__all__ = ["MIN_CORNER_ANGLE_DEG", "Z_68", "Z_95", "PlanUncertainty", "depth_sigma_m", "edge_lines",
           "edge_columns", "plan_uncertainty"]

MIN_CORNER_ANGLE_DEG = 10.0  # two wall lines meeting at less than this do not pin their corner
Z_68 = 1.0  # half-width of the 68.3 % Gaussian interval, in sigmas
Z_95 = 2.0  # ... of the 95.4 % interval


def depth_sigma_m(floor_lat: np.ndarray, sigma_lat: np.ndarray, camera_height_m: float) -> np.ndarray:
    """Per-column depth standard deviation ``s = |sigma| (d^2 + h^2) / h`` (metres).

    Args:
        floor_lat: ``(W,)`` floor-boundary latitude (radians, negative below the horizon).
        sigma_lat: ``(W,)`` its standard deviation (radians).
        camera_height_m: ``h`` (metres).

    The depth is clipped to ``[MIN_DEPTH_M, MAX_DEPTH_M]`` as the floor plan's (a boundary at
    or above the horizon is the farthest wall), so the result is finite. NaN sigma -> 0.
    """
    h = float(camera_height_m)
    d = geometry.floor_lat_to_depth(np.asarray(floor_lat, np.float64), h)
    d = np.where(np.isfinite(d), np.clip(d, MIN_DEPTH_M, MAX_DEPTH_M), MAX_DEPTH_M)
    sig = np.nan_to_num(np.abs(np.asarray(sigma_lat, np.float64)), nan=0.0, posinf=0.0)
    return sig * (d**2 + h**2) / h


def edge_lines(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per edge ``i`` (vertex ``i`` to ``i + 1``) of a counter-clockwise polygon ``(K, 2)``:
    ``(t (K, 2) unit direction, n (K, 2) outward unit normal, o (K,) distance n . v_i, L (K,) length)``."""
    v = np.asarray(vertices, np.float64)
    e = np.roll(v, -1, axis=0) - v
    length = np.linalg.norm(e, axis=1)
    t = e / np.maximum(length, 1e-12)[:, None]
    n = np.stack([t[:, 1], -t[:, 0]], axis=1)  # right of the direction: outward for a CCW polygon
    return t, n, np.einsum("kj,kj->k", n, v), length


def edge_columns(vertex_columns: np.ndarray, width: int) -> list[np.ndarray]:
    """The columns whose centre lies within each edge's span of directions (left to right).

    ``vertex_columns`` ``(K,)`` are continuous column coordinates (:attr:`FloorPlan.vertex_columns`).
    An edge spanning no column centre (a radial edge, a short wall) gets the column nearest
    to its middle direction.
    """
    c = np.asarray(vertex_columns, np.float64)
    cols = np.arange(width)
    out = []
    for i in range(len(c)):
        a, b = c[i], c[(i + 1) % len(c)]
        span = (b - a) % width
        idx = np.flatnonzero(((cols - a) % width) <= span)
        if not len(idx):
            idx = np.array([int(round(a + span / 2)) % width])
        out.append(idx)
    return out


@dataclass
class PlanUncertainty:
    """A floor plan's ± (all metres; one entry per edge of the plan's ``vertices_m``).

    Attributes:
        distance_m: ``(K,)`` the edge's perpendicular distance from the camera.
        distance_sigma_m: ``(K,)`` its standard deviation (0 for radial occlusion edges).
        length_sigma_m: ``(K,)`` standard deviation of the edge's length.
        area_m2: the plan's area.
        area_sigma_m2: its standard deviation.
        scale: the calibration factor the sigma was multiplied by (1: raw).
        profile: the calibration profile used (``"raw"`` without a calibration).
        calibration: a short record of the calibration (rooms, coverage), for the JSON.
    """

    distance_m: np.ndarray
    distance_sigma_m: np.ndarray
    length_sigma_m: np.ndarray
    area_m2: float
    area_sigma_m2: float
    scale: float = 1.0
    profile: str = "raw"
    calibration: dict[str, Any] = field(default_factory=dict)

    def area_interval_m2(self, z: float = Z_68) -> tuple[float, float]:
        """``(area - z sigma, area + z sigma)``, the lower end clipped at 0 (``z = 1``: 68.3 %)."""
        return max(0.0, self.area_m2 - z * self.area_sigma_m2), self.area_m2 + z * self.area_sigma_m2


def _vertex_jacobian(v: np.ndarray, n: np.ndarray, kinds: list[str]) -> np.ndarray:
    """``J (K, K, 2)``: ``J[i, j]`` = how vertex ``i`` moves per metre of edge ``j``'s offset."""
    k = len(v)
    jac = np.zeros((k, k, 2))
    sin_min = math.sin(math.radians(MIN_CORNER_ANGLE_DEG))
    for i in range(k):
        a, b = (i - 1) % k, i
        m = np.stack([n[a], n[b]])  # (2, 2): rows n_a, n_b
        det = float(np.linalg.det(m))
        if abs(det) >= sin_min:
            inv = np.linalg.inv(m)  # v = inv @ (o_a, o_b)
            jac[i, a] += inv[:, 0]
            jac[i, b] += inv[:, 1]
            continue
        r = v[i] / max(float(np.linalg.norm(v[i])), 1e-12)
        walls = [j for j in (a, b) if kinds[j] == "wall" and float(n[j] @ r) > 1e-6]
        for j in walls:
            jac[i, j] += r / float(n[j] @ r) / len(walls)
    return jac


def plan_uncertainty(plan: FloorPlan, floor_lat: np.ndarray, sigma_lat: np.ndarray, camera_height_m: float,
                     scale: float = 1.0, profile: str = "raw",
                     calibration: dict[str, Any] | None = None) -> PlanUncertainty:
    """The first-order ± of ``plan``'s walls and area from the per-column sigma (module docstring).

    Args:
        plan: the floor plan made from ``floor_lat``.
        floor_lat: ``(W,)`` the floor boundary the plan was made from (radians).
        sigma_lat: ``(W,)`` its standard deviation (radians), e.g. the initial stage's.
        camera_height_m: metres.
        scale: calibration factor on ``sigma_lat`` (:meth:`u2rle.calibration.Calibration.scale_for`).
        profile / calibration: recorded as given.
    """
    lat = np.asarray(floor_lat, np.float64).ravel()
    w = len(lat)
    if np.asarray(sigma_lat).size != w:
        raise ValueError(f"sigma has {np.asarray(sigma_lat).size} columns, floor_lat has {w}")
    if not scale >= 0:
        raise ValueError(f"calibration scale must be >= 0, got {scale}")
    h = float(camera_height_m)
    v = np.asarray(plan.vertices_m, np.float64)
    t, n, o, _ = edge_lines(v)
    s = scale * depth_sigma_m(lat, np.asarray(sigma_lat).ravel(), h)  # (W,)
    d = geometry.floor_lat_to_depth(lat, h)
    d = np.where(np.isfinite(d), np.clip(d, MIN_DEPTH_M, MAX_DEPTH_M), MAX_DEPTH_M)
    wts = 1.0 / (d**2 + h**2) ** 2  # the wall fit's weights (u2rle.floorplan)
    rays = geometry.lon_to_dir(geometry.column_lons(w))  # (W, 2)
    k = len(v)
    sig_o = np.zeros(k)
    for i, idx in enumerate(edge_columns(plan.vertex_columns, w)):
        if plan.edge_kinds[i] != "wall":
            continue  # a radial edge lies on a ray through the camera: no offset to be wrong about
        proj = np.clip(rays[idx] @ n[i], 0.0, None)  # (n . r) per column
        sig_o[i] = float((wts[idx] * proj * s[idx]).sum() / wts[idx].sum())
    jac = _vertex_jacobian(v, n, plan.edge_kinds)  # (K vertices, K edges, 2)
    dlen = np.einsum("id,ijd->ij", t, np.roll(jac, -1, axis=0) - jac)  # (K edges, K offsets)
    prev, nxt = np.roll(v, 1, axis=0), np.roll(v, -1, axis=0)
    grad_area = 0.5 * np.stack([nxt[:, 1] - prev[:, 1], prev[:, 0] - nxt[:, 0]], axis=1)  # (K, 2) dA/dv_i
    darea = np.einsum("id,ijd->j", grad_area, jac)  # (K offsets,)
    return PlanUncertainty(
        distance_m=np.abs(o),
        distance_sigma_m=sig_o,
        length_sigma_m=np.sqrt((dlen**2 * sig_o[None] ** 2).sum(1)),
        area_m2=float(abs(geometry.polygon_area(v))),
        area_sigma_m2=float(np.sqrt((darea**2 * sig_o**2).sum())),
        scale=float(scale),
        profile=profile,
        calibration=dict(calibration or {}),
    )
