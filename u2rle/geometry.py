"""Panorama geometry: the one place where pixels, angles, depths and floor polygons meet.

Every conversion in u2rle goes through this module. Pure numpy, float64.

Conventions (stated once, pinned by ``tests/test_geometry.py``)
-----------------------------------------------------------------
Image
    An equirectangular panorama is ``H x W`` with ``W = 2 H``. Pixel indices are
    *centre based*: pixel ``c`` covers ``[c - 0.5, c + 0.5)`` in the continuous column
    coordinate, so a continuous coordinate equal to an integer sits on a pixel centre
    (HorizonNet's ``label_cor`` coordinates use the same convention).
Longitude (azimuth) ``theta``
    ``theta = ((c + 0.5) / W - 0.5) * 2 pi`` in ``[-pi, pi)``; the image centre is
    ``theta = 0`` and longitude grows to the right.
Latitude ``phi``
    ``phi = (0.5 - (v + 0.5) / H) * pi`` in ``(-pi/2, pi/2)``, **positive up**; the
    horizon is at row ``H/2 - 0.5`` and the floor boundary always has ``phi < 0``.
Floor plane (world frame, metres, camera at the origin)
    ZInD's local frame: the column of longitude ``theta`` looks along
    ``(x, y) = (-sin theta, cos theta)``, i.e. ``theta = atan2(-x, y)``; the image centre
    looks along ``+y``. Walking the columns left to right turns counter-clockwise, so
    per-column boundary points form a counter-clockwise polygon.
Heights
    ``camera_height`` is the camera's height above the floor; ``ceiling_height`` is the
    floor-to-ceiling height (both metres). The floor is at ``z = -camera_height`` and the
    ceiling at ``z = ceiling_height - camera_height``.
Depth
    The horizontal distance from the camera to the wall along a column:
    floor boundary ``d = h_cam / tan(-phi)``, ceiling boundary
    ``d = (h_ceil - h_cam) / tan(phi)``. A boundary at or beyond the horizon means an
    infinitely distant wall (``inf``), never a NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "col_to_lon",
    "lon_to_col",
    "row_to_lat",
    "lat_to_row",
    "column_lons",
    "lon_to_dir",
    "xy_to_lon",
    "segment_columns",
    "floor_lat_to_depth",
    "depth_to_floor_lat",
    "ceil_lat_to_depth",
    "depth_to_ceil_lat",
    "raycast_depth",
    "polygon_columns",
    "boundary_to_polygon",
    "polygon_area",
    "clean_polygon",
    "validate_polygon",
    "visible_corner_columns",
    "visibility_polygon",
    "corner_target",
]

TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------------------
# Pixels <-> angles
# --------------------------------------------------------------------------------------
def col_to_lon(col: np.ndarray | float, width: int) -> np.ndarray:
    """Column coordinate (pixel centres at integers) -> longitude in radians.

    ``theta = ((col + 0.5) / width - 0.5) * 2 pi``. Works on any shape.
    """
    return ((np.asarray(col, dtype=np.float64) + 0.5) / width - 0.5) * TWO_PI


def lon_to_col(lon: np.ndarray | float, width: int) -> np.ndarray:
    """Longitude in radians -> continuous column coordinate (inverse of :func:`col_to_lon`).

    No wrapping is applied: ``lon`` in ``[-pi, pi)`` maps into ``[-0.5, width - 0.5)``.
    """
    return (np.asarray(lon, dtype=np.float64) / TWO_PI + 0.5) * width - 0.5


def row_to_lat(row: np.ndarray | float, height: int) -> np.ndarray:
    """Row coordinate (pixel centres at integers) -> latitude in radians, positive up."""
    return (0.5 - (np.asarray(row, dtype=np.float64) + 0.5) / height) * np.pi


def lat_to_row(lat: np.ndarray | float, height: int) -> np.ndarray:
    """Latitude in radians (positive up) -> continuous row coordinate."""
    return (0.5 - np.asarray(lat, dtype=np.float64) / np.pi) * height - 0.5


def column_lons(width: int) -> np.ndarray:
    """Longitudes of the ``width`` column centres, shape ``(width,)``."""
    return col_to_lon(np.arange(width), width)


# --------------------------------------------------------------------------------------
# Angles <-> floor plane
# --------------------------------------------------------------------------------------
def lon_to_dir(lon: np.ndarray | float) -> np.ndarray:
    """Longitude -> unit horizontal direction ``(..., 2)`` as ``(x, y) = (-sin, cos)``."""
    lon = np.asarray(lon, dtype=np.float64)
    return np.stack([-np.sin(lon), np.cos(lon)], axis=-1)


def xy_to_lon(xy: np.ndarray) -> np.ndarray:
    """Floor-plane points ``(..., 2)`` -> longitude ``atan2(-x, y)`` in ``[-pi, pi]``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.arctan2(-xy[..., 0], xy[..., 1])


def segment_columns(a: np.ndarray, b: np.ndarray, width: int) -> np.ndarray:
    """Boolean ``(width,)``: the columns whose centre ray passes through the floor-plane
    segment ``a``-``b`` (camera at the origin; the shorter arc between the ends' longitudes,
    so a segment behind the camera spans the +-pi seam). Either order of the ends."""
    def wrap(x: np.ndarray | float) -> np.ndarray:
        return (np.asarray(x) + np.pi) % TWO_PI - np.pi

    la, lb = xy_to_lon(a), xy_to_lon(b)
    d = float(wrap(lb - la))
    t = wrap(column_lons(width) - la) * (1.0 if d >= 0 else -1.0)
    return (t >= 0) & (t <= abs(d))


# --------------------------------------------------------------------------------------
# Boundaries <-> depth
# --------------------------------------------------------------------------------------
def floor_lat_to_depth(floor_lat: np.ndarray | float, camera_height: float | np.ndarray) -> np.ndarray:
    """Floor-boundary latitude -> horizontal wall distance (metres).

    ``d = h_cam / tan(-phi)``; a latitude at or above the horizon (``phi >= 0``) gives
    ``inf``. ``camera_height`` broadcasts against ``floor_lat``.
    """
    lat = np.asarray(floor_lat, dtype=np.float64)
    h = np.asarray(camera_height, dtype=np.float64)
    down = -lat
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = h / np.tan(np.where(down > 0, down, 1.0))
    return np.where(down > 0, depth, np.inf)


def depth_to_floor_lat(depth: np.ndarray | float, camera_height: float | np.ndarray) -> np.ndarray:
    """Horizontal wall distance -> floor-boundary latitude ``-atan2(h_cam, d)`` (radians)."""
    return -np.arctan2(np.asarray(camera_height, dtype=np.float64), np.asarray(depth, dtype=np.float64))


def ceil_lat_to_depth(
    ceil_lat: np.ndarray | float, camera_height: float | np.ndarray, ceiling_height: float | np.ndarray
) -> np.ndarray:
    """Ceiling-boundary latitude -> horizontal wall distance ``(h_ceil - h_cam) / tan(phi)``.

    A latitude at or below the horizon gives ``inf``.
    """
    lat = np.asarray(ceil_lat, dtype=np.float64)
    up = np.asarray(ceiling_height, dtype=np.float64) - np.asarray(camera_height, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = up / np.tan(np.where(lat > 0, lat, 1.0))
    return np.where(lat > 0, depth, np.inf)


def depth_to_ceil_lat(
    depth: np.ndarray | float, camera_height: float | np.ndarray, ceiling_height: float | np.ndarray
) -> np.ndarray:
    """Horizontal wall distance -> ceiling-boundary latitude ``atan2(h_ceil - h_cam, d)``."""
    up = np.asarray(ceiling_height, dtype=np.float64) - np.asarray(camera_height, dtype=np.float64)
    return np.arctan2(up, np.asarray(depth, dtype=np.float64))


# --------------------------------------------------------------------------------------
# Polygons
# --------------------------------------------------------------------------------------
def _as_polygon(polygon: np.ndarray, name: str = "polygon") -> np.ndarray:
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array of floor points, got shape {poly.shape}")
    if not np.all(np.isfinite(poly)):
        raise ValueError(f"{name}: contains non-finite coordinates")
    return poly


def polygon_area(polygon: np.ndarray) -> float:
    """Signed shoelace area of an ``(N, 2)`` polygon; positive when counter-clockwise."""
    p = _as_polygon(polygon)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clean_polygon(polygon: np.ndarray, tol: float = 1e-9, angle_tol: float = 1e-6) -> np.ndarray:
    """Drop repeated vertices, a closing duplicate and collinear vertices; orient CCW.

    ``tol`` is a length (metres) under which consecutive vertices are merged and
    ``angle_tol`` the turning angle (radians) under which a vertex counts as collinear.
    Returns an ``(M, 2)`` float64 array (``M`` may drop below 3 for degenerate input:
    :func:`validate_polygon` reports that).
    """
    p = _as_polygon(polygon)
    if len(p) == 0:
        return p
    keep = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1) > tol
    p = p[keep] if keep.any() else p[:1]
    changed = True
    while changed and len(p) >= 3:
        prev_v = p - np.roll(p, 1, axis=0)
        next_v = np.roll(p, -1, axis=0) - p
        cross = prev_v[:, 0] * next_v[:, 1] - prev_v[:, 1] * next_v[:, 0]
        dot = np.einsum("ij,ij->i", prev_v, next_v)
        turn = np.abs(np.arctan2(cross, dot))
        collinear = turn < angle_tol
        changed = bool(collinear.any())
        if changed:
            # remove one at a time (the straightest) so that zig-zags are handled exactly
            p = np.delete(p, int(np.argmin(turn)), axis=0)
    if len(p) >= 3 and polygon_area(p) < 0:
        p = p[::-1].copy()
    return p


def _segments_intersect_properly(p: np.ndarray) -> bool:
    """True if two non-adjacent edges of the closed polygon ``p`` intersect or touch."""
    n = len(p)
    a = p
    b = np.roll(p, -1, axis=0)
    for i in range(n):
        # compare edge i against edges j > i + 1 (skip the neighbours)
        j = np.arange(i + 2, n)
        if i == 0:
            j = j[j != n - 1]
        if len(j) == 0:
            continue
        if _intersect(a[i], b[i], a[j], b[j]).any():
            return True
    return False


def _cross2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Segment p1p2 against segments q1q2 ``(K, 2)``: closed-segment intersection test."""
    d1 = _cross2(q2 - q1, p1 - q1)
    d2 = _cross2(q2 - q1, p2 - q1)
    d3 = _cross2(np.broadcast_to(p2 - p1, q1.shape), q1 - p1)
    d4 = _cross2(np.broadcast_to(p2 - p1, q2.shape), q2 - p1)
    proper = (d1 * d2 < -eps) & (d3 * d4 < -eps)

    def on_seg(a, b, c, d):  # c lies on segment ab, given d = cross == 0
        lo, hi = np.minimum(a, b) - eps, np.maximum(a, b) + eps
        return (np.abs(d) <= eps) & np.all((lo <= c) & (c <= hi), axis=-1)

    p1b = np.broadcast_to(p1, q1.shape)
    p2b = np.broadcast_to(p2, q1.shape)
    touch = on_seg(q1, q2, p1b, d1) | on_seg(q1, q2, p2b, d2) | on_seg(p1b, p2b, q1, d3) | on_seg(p1b, p2b, q2, d4)
    return proper | touch


def _point_in_polygon(point: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd rule; points on an edge count as outside."""
    x, y = float(point[0]), float(point[1])
    a = poly
    b = np.roll(poly, -1, axis=0)
    # on-edge check
    e = b - a
    w = np.array([x, y]) - a
    cross = _cross2(e, w)
    t = np.einsum("ij,ij->i", w, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
    if np.any((np.abs(cross) <= 1e-12 * np.maximum(1.0, np.linalg.norm(e, axis=1))) & (t >= 0) & (t <= 1)):
        return False
    cond = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.count_nonzero(cond & (x < xint)) % 2 == 1)


def validate_polygon(polygon: np.ndarray, name: str = "polygon", camera_inside: bool = True) -> np.ndarray:
    """Check a floor polygon and return it cleaned (see :func:`clean_polygon`).

    Raises ``ValueError`` naming ``name`` when the polygon has fewer than 3 distinct
    vertices, zero area, intersects itself, or (``camera_inside``) does not contain the
    camera at the origin strictly inside.
    """
    p = _as_polygon(polygon, name)
    raw_n = len(p)
    p = clean_polygon(p)
    if len(p) < 3:
        raise ValueError(f"{name}: a floor polygon needs at least 3 distinct, non-collinear vertices (got {raw_n})")
    if abs(polygon_area(p)) < 1e-12:
        raise ValueError(f"{name}: polygon has zero area")
    if _segments_intersect_properly(p):
        raise ValueError(f"{name}: polygon intersects itself")
    if camera_inside and not _point_in_polygon(np.zeros(2), p):
        raise ValueError(f"{name}: the camera (origin) is not strictly inside the polygon")
    return p


# --------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------
def _edges(polygons: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    starts, ends = [], []
    for poly in polygons:
        p = _as_polygon(poly)
        starts.append(p)
        ends.append(np.roll(p, -1, axis=0))
    return np.concatenate(starts), np.concatenate(ends)


def raycast_depth(
    polygon: np.ndarray,
    lons: np.ndarray,
    occluders: Sequence[np.ndarray] = (),
    min_depth: np.ndarray | float = 0.0,
    chunk: int = 4096,
) -> np.ndarray:
    """Horizontal distance from the origin to the nearest wall along each longitude.

    Args:
        polygon: ``(N, 2)`` room polygon (metres), camera at the origin, inside it.
        lons: ``(K,)`` longitudes (radians).
        occluders: extra closed polygons ``(M_j, 2)`` whose edges also block rays
            (e.g. ZInD ``internal`` partitions).
        min_depth: hits nearer than this (scalar or ``(K,)``) are ignored; used to look
            past a grazed corner.

    Returns:
        ``(K,)`` distances in metres; ``inf`` where a ray hits nothing.

    Each ray is cast against every edge and the nearest hit with ``t > 0`` is kept, so
    walls hidden behind others are handled exactly.
    """
    a, b = _edges([polygon, *occluders])  # (E, 2) each
    e = b - a  # (E, 2)
    lons = np.asarray(lons, dtype=np.float64).ravel()
    min_t = np.broadcast_to(np.maximum(np.asarray(min_depth, dtype=np.float64), 1e-12), lons.shape)
    out = np.empty(len(lons))
    for s in range(0, len(lons), chunk):
        r = lon_to_dir(lons[s : s + chunk])[:, None, :]  # (K, 1, 2)
        denom = _cross2(r, e[None])  # (K, E)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross2(a[None], e[None]) / denom  # distance along the ray
            u = _cross2(a[None], r) / denom  # position along the edge, 0..1
        ok = (np.abs(denom) > 1e-15) & (u >= -1e-12) & (u <= 1 + 1e-12) & (t > min_t[s : s + chunk, None])
        out[s : s + chunk] = np.where(ok, t, np.inf).min(axis=1)
    return out


def polygon_columns(
    polygon: np.ndarray,
    width: int,
    camera_height: float,
    ceiling_height: float,
    occluders: Sequence[np.ndarray] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column ground truth of a room: ``(floor_lat, ceil_lat, depth)``, each ``(width,)``.

    The column-centre longitudes are ray-cast against the polygon (and occluders);
    latitudes follow from the depth and the camera / ceiling heights (metres).
    """
    depth = raycast_depth(polygon, column_lons(width), occluders)
    return (
        depth_to_floor_lat(depth, camera_height),
        depth_to_ceil_lat(depth, camera_height, ceiling_height),
        depth,
    )


def boundary_to_polygon(floor_lat: np.ndarray, camera_height: float) -> np.ndarray:
    """Per-column floor boundary ``(W,)`` -> floor polygon ``(W, 2)`` in metres.

    One vertex per column at its centre longitude (no post-processing), counter-clockwise.
    Raises ``ValueError`` if a column's boundary is at or above the horizon (its wall
    would be infinitely far).
    """
    lat = np.asarray(floor_lat, dtype=np.float64).ravel()
    depth = floor_lat_to_depth(lat, camera_height)
    if not np.all(np.isfinite(depth)):
        bad = np.flatnonzero(~np.isfinite(depth))
        raise ValueError(f"floor boundary reaches the horizon at {len(bad)} column(s), first at column {bad[0]}")
    return depth[:, None] * lon_to_dir(column_lons(len(lat)))


# --------------------------------------------------------------------------------------
# Corners
# --------------------------------------------------------------------------------------
def visible_corner_columns(
    polygon: np.ndarray,
    width: int,
    occluders: Sequence[np.ndarray] = (),
    rel_tol: float = 1e-6,
) -> np.ndarray:
    """Continuous column coordinates of the wall-wall corners the camera can see.

    A vertex (of the room polygon or an occluder) is visible when the ray towards it
    hits nothing nearer than the vertex itself. Sorted ascending, shape ``(K,)``.
    """
    verts = [clean_polygon(polygon), *[clean_polygon(o) for o in occluders]]
    pts = np.concatenate([v for v in verts if len(v)])
    dist = np.linalg.norm(pts, axis=1)
    lons = xy_to_lon(pts)
    hit = raycast_depth(polygon, lons, occluders)
    visible = hit >= dist * (1 - rel_tol) - 1e-9
    cols = np.mod(lon_to_col(lons[visible], width) + 0.5, width) - 0.5
    return np.sort(cols)


def visibility_polygon(
    polygon: np.ndarray,
    occluders: Sequence[np.ndarray] = (),
    eps: float = 1e-6,
) -> np.ndarray:
    """The part of the floor the camera sees, as a star-shaped CCW polygon ``(M, 2)``.

    Visible vertices are kept exactly. Where a visible vertex hides a farther wall (the
    rays just beside it, ``eps`` radians away, reach much farther), the polygon steps
    out along the grazing ray to the exact far hit. For a room without occlusion this is
    the room polygon itself (cleaned). It is what a per-column boundary can represent.
    """
    room = clean_polygon(polygon)
    occ = [clean_polygon(o) for o in occluders]
    verts = np.concatenate([room, *occ]) if occ else room
    lons = xy_to_lon(verts)
    dist = np.linalg.norm(verts, axis=1)
    hit = raycast_depth(room, lons, occ)
    vis = hit >= dist * (1 - 1e-9) - 1e-12
    verts, lons, dist = verts[vis], lons[vis], dist[vis]
    left = raycast_depth(room, lons - eps, occ)
    right = raycast_depth(room, lons + eps, occ)
    far = raycast_depth(room, lons, occ, min_depth=dist * (1 + 1e-9) + 1e-12)
    step = 1 + 1e-3
    keys: list[tuple[float, int]] = []
    pts: list[np.ndarray] = []
    for i in range(len(verts)):
        a = float(np.mod(lons[i], TWO_PI))
        far_pt = far[i] * lon_to_dir(lons[i])
        if left[i] > dist[i] * step and np.isfinite(far[i]):
            keys.append((a, 0))
            pts.append(far_pt)
        keys.append((a, 1))
        pts.append(verts[i])
        if right[i] > dist[i] * step and np.isfinite(far[i]):
            keys.append((a, 2))
            pts.append(far_pt)
    order = sorted(range(len(keys)), key=keys.__getitem__)
    return clean_polygon(np.array([pts[i] for i in order]), tol=1e-9, angle_tol=1e-9)


def corner_target(corner_cols: np.ndarray, width: int, base: float = 0.96) -> np.ndarray:
    """Continuous corner target per column: ``base ** dist`` (HorizonNet).

    ``dist`` is the wrap-around distance, in columns, from each column centre to the
    nearest corner. ``(width,)`` float64 in ``(0, 1]``; all zeros without corners.
    """
    cols = np.asarray(corner_cols, dtype=np.float64).ravel()
    if cols.size == 0:
        return np.zeros(width)
    diff = np.abs(np.arange(width)[:, None] - cols[None, :])  # (W, K)
    dist = np.minimum(diff, width - diff).min(axis=1)
    return base**dist
