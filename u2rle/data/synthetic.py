"""The embedded default dataset: procedural rooms rendered as equirectangular panoramas.

No download needed: every command's default data, the CI data, and the controlled
benchmark for distant walls (``profile="far"``).

>>> train = open_synthetic(n=100, seed=0)                 # lazy: rooms are made on access
>>> s = train[42]                                          # synthetic-s0-train-000042
>>> image = s.load_image(1024)                             # (512, 1024, 3) uint8 RGB
>>> floor_lat, ceil_lat, depth_m = s.columns(1024)        # exact ground truth
>>> export("out/synth", n=100, seed=0, width=1024)        # img/*.png + label/*.json

Sample identity is ``(seed, split stream, index)``: sample ``i`` of a split is drawn from
``np.random.default_rng([seed, stream_id, i])`` alone (no global random state), so it is
the same room in any process, at any width and in any order of access. The ground truth
is the wall boundary: furniture occludes the floor boundary in the picture but does not
change ``polygon_m`` (as in furnished Structured3D); ``occluders_m`` is empty.

Room types (``meta["room_type"]``): ``rectangle``, ``L``, ``T``, ``U``, ``manhattan`` (other
rectilinear rooms, 6 to 14 corners), ``non_manhattan`` (angled walls) and ``open_space``
(large open plans, up to 15 m). ``profile`` sets the mix and the sizes, hence the
distribution of per-column wall distance: ``"default"`` is close to ZInD's imbalance,
``"far"`` is for distant-wall studies. Measured over 400 rooms (seed 0, ``--stats``):

=========  ===========  ==========  ===========  ========  =========================
profile    <= 4 m       > 7 m       > 10 m       max       room types
=========  ===========  ==========  ===========  ========  =========================
default    89.3 %       1.4 %       0.04 %       11.5 m    40 % rectangles, 10 % open
far        36.0 %       28.3 %      7.7 %        18.6 m    24 % rectangles, 30 % open
=========  ===========  ==========  ===========  ========  =========================

Re-measure with ``python -m u2rle.data.synthetic --stats [--n 400]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from u2rle import geometry
from u2rle.data import SampleList
from u2rle.data.render import (
    FURNITURE_PALETTE,
    RENDER_VERSION,
    Box,
    RealLook,
    Room,
    WallFeature,
    random_style,
    render_room,
)
from u2rle.data.sample import LayoutSample, check_width

__all__ = [
    "GENERATOR_VERSION",
    "ROOM_TYPES",
    "PROFILES",
    "STREAMS",
    "Profile",
    "SyntheticRender",
    "SyntheticDataset",
    "open_synthetic",
    "generate_room",
    "is_manhattan",
    "export",
]

GENERATOR_VERSION = "synth-1"  # bump whenever the rooms of a given (seed, stream, index) change
ROOM_TYPES = ("rectangle", "L", "T", "U", "manhattan", "non_manhattan", "open_space")
STREAMS = {"train": 0, "val": 1, "test": 2}
MAX_EXTENT_M = 15.0  # the largest room side
WALL_CLEARANCE_M = 0.3  # the camera keeps at least this far from every wall
GRID_M = 0.05  # room coordinates are snapped to this grid before rotation
MANHATTAN_TOL_DEG = 2.0
CAMERA_HEIGHT_M = (1.2, 1.7)
CEILING_HEIGHT_M = (2.3, 3.5)
FAR_DRAW_STREAM = 7  # the far_frac draw's own random stream (see SyntheticDataset.room_profile)
ROOM_CACHE_SIZE = 4096  # generated rooms kept per dataset object (a few kB each)


@dataclass(frozen=True)
class Profile:
    """A room distribution: the room-type mix and a size factor applied to every type.

    ``size`` scales all room dimensions (then clipped to :data:`MAX_EXTENT_M`);
    ``centred`` is the fraction of cameras drawn near the room's middle (the others are
    uniform over the room, at least :data:`WALL_CLEARANCE_M` from the walls).
    """

    name: str
    mix: dict[str, float]
    size: float
    centred: float


PROFILES = {
    "default": Profile(
        "default",
        {
            "rectangle": 0.39,
            "L": 0.14,
            "T": 0.05,
            "U": 0.05,
            "manhattan": 0.14,
            "non_manhattan": 0.14,
            "open_space": 0.09,
        },
        size=0.9,
        centred=0.5,
    ),
    "far": Profile(
        "far",
        {
            "rectangle": 0.22,
            "L": 0.14,
            "T": 0.06,
            "U": 0.06,
            "manhattan": 0.12,
            "non_manhattan": 0.10,
            "open_space": 0.30,
        },
        size=2.2,
        centred=0.7,
    ),
}


# --------------------------------------------------------------------------------------
# Shapes (canonical frame, metres, axis-aligned where Manhattan)
# --------------------------------------------------------------------------------------
def _snap(v: float) -> float:
    return round(v / GRID_M) * GRID_M


def _dim(rng: np.random.Generator, lo: float, hi: float, size: float) -> float:
    return _snap(min(MAX_EXTENT_M, rng.uniform(lo, hi) * size))


def _rect_sides(rng: np.random.Generator, size: float) -> tuple[float, float]:
    u = rng.random()
    if u < 0.25:
        a = rng.uniform(1.8, 3.0)
    elif u < 0.8:
        a = rng.uniform(3.0, 5.0)
    else:
        a = rng.uniform(4.5, 7.5)
    b = a * rng.uniform(0.6, 1.6)
    return _snap(min(MAX_EXTENT_M, a * size)), _snap(float(np.clip(b * size, 1.6, MAX_EXTENT_M)))


def _shape_rectangle(rng: np.random.Generator, size: float) -> Polygon:
    a, b = _rect_sides(rng, size)
    return box(0, 0, a, b)


def _shape_L(rng: np.random.Generator, size: float) -> Polygon:
    w, d = _dim(rng, 3.5, 7.0, size), _dim(rng, 3.0, 6.5, size)
    nw, nd = _snap(w * rng.uniform(0.3, 0.6)), _snap(d * rng.uniform(0.3, 0.6))
    return box(0, 0, w, d).difference(box(w - nw, d - nd, w + 1, d + 1))


def _shape_T(rng: np.random.Generator, size: float) -> Polygon:
    w1, d1 = _dim(rng, 4.5, 8.5, size), _dim(rng, 2.0, 3.8, size)
    w2 = _snap(w1 * rng.uniform(0.3, 0.55))
    d2 = _dim(rng, 1.8, 4.0, size)
    x2 = _snap(rng.uniform(0.15, 0.85 - w2 / w1) * w1)
    return box(0, 0, w1, d1).union(box(x2, -d2, x2 + w2, 0.0))


def _shape_U(rng: np.random.Generator, size: float) -> Polygon:
    w, d = _dim(rng, 4.5, 8.5, size), _dim(rng, 3.5, 7.0, size)
    nw = _snap(w * rng.uniform(0.3, 0.5))
    nd = _snap(d * rng.uniform(0.3, 0.55))
    x0 = _snap(rng.uniform(0.2, 0.8 - nw / w) * w)
    return box(0, 0, w, d).difference(box(x0, d - nd, x0 + nw, d + 1))


def _shape_manhattan(rng: np.random.Generator, size: float) -> Polygon:
    """A base rectangle with 2 to 4 rectangles added or cut at its sides."""
    w, d = _rect_sides(rng, size * 1.15)
    poly: Any = box(0, 0, w, d)
    for _ in range(int(rng.integers(2, 5))):
        minx, miny, maxx, maxy = poly.bounds
        ew, ed = _snap(rng.uniform(0.8, 0.5 * w + 0.8)), _snap(rng.uniform(0.6, 0.4 * d + 0.8))
        side = int(rng.integers(4))
        if side == 0:
            x = _snap(rng.uniform(minx, maxx - ew))
            r = box(x, maxy - ed * rng.uniform(0.2, 0.9), x + ew, maxy + ed * rng.uniform(-0.6, 0.8))
        elif side == 1:
            x = _snap(rng.uniform(minx, maxx - ew))
            r = box(x, miny - ed * rng.uniform(-0.6, 0.8), x + ew, miny + ed * rng.uniform(0.2, 0.9))
        elif side == 2:
            y = _snap(rng.uniform(miny, maxy - ed))
            r = box(maxx - ew * rng.uniform(0.2, 0.9), y, maxx + ew * rng.uniform(-0.6, 0.8), y + ed)
        else:
            y = _snap(rng.uniform(miny, maxy - ed))
            r = box(minx - ew * rng.uniform(-0.6, 0.8), y, minx + ew * rng.uniform(0.2, 0.9), y + ed)
        r = shapely.set_precision(r, GRID_M)
        cand = poly.union(r) if rng.random() < 0.6 else poly.difference(r)
        if cand.geom_type == "Polygon" and not cand.interiors and cand.area > 0.5 * poly.area:
            poly = cand
    return poly


def _shape_non_manhattan(rng: np.random.Generator, size: float) -> Polygon:
    """Angled walls: chamfered corners, a skewed wall, a bay, or a free polygon."""
    kind = rng.choice(["chamfer", "skew", "bay", "free"], p=[0.35, 0.25, 0.15, 0.25])
    if kind == "free":
        k = int(rng.integers(5, 9))
        ang = np.linspace(0, 2 * np.pi, k, endpoint=False) + rng.uniform(-0.25, 0.25, k) * (2 * np.pi / k)
        rad = rng.uniform(1.6, 3.6, k) * size
        pts = np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1)
        return Polygon(pts).convex_hull if rng.random() < 0.6 else Polygon(pts)
    a, b = _rect_sides(rng, size * 1.1)
    a, b = max(a, 2.6), max(b, 2.6)
    if kind == "chamfer":
        pts = [[0, 0], [a, 0], [a, b], [0, b]]
        out = []
        corners = set(rng.choice(4, size=int(rng.integers(1, 3)), replace=False).tolist())
        for i, p in enumerate(pts):
            if i in corners:
                prev, nxt = np.array(pts[i - 1], float), np.array(pts[(i + 1) % 4], float)
                p = np.array(p, float)
                c1 = rng.uniform(0.5, min(1.8, 0.4 * np.linalg.norm(prev - p)))
                c2 = rng.uniform(0.5, min(1.8, 0.4 * np.linalg.norm(nxt - p)))
                if abs(c1 - c2) < 0.25:  # keep the angle away from 45 deg too
                    c2 = c2 + 0.4 if c2 < 1.2 else c2 - 0.4
                out.append(p + (prev - p) / np.linalg.norm(prev - p) * c1)
                out.append(p + (nxt - p) / np.linalg.norm(nxt - p) * c2)
            else:
                out.append(np.array(p, float))
        return Polygon(out)
    if kind == "skew":
        dx = rng.uniform(0.4, 0.35 * a) * rng.choice([-1, 1])
        return Polygon([[0, 0], [a, 0], [a + dx * (rng.random() < 0.5), b], [dx * (rng.random() < 0.7), b]])
    # bay: one side pushed out as a trapezoid
    depth = rng.uniform(0.5, 1.3)
    inset = rng.uniform(0.3, 0.35 * a)
    x0, x1 = sorted(rng.uniform(0.05, 0.95, 2) * a)
    if x1 - x0 < 1.5:
        x0, x1 = 0.1 * a, 0.9 * a
    inset = min(inset, 0.3 * (x1 - x0))
    return Polygon(
        [[0, 0], [a, 0], [a, b], [x1, b], [x1 - inset, b + depth], [x0 + inset, b + depth], [x0, b], [0, b]]
    )


def _shape_open_space(rng: np.random.Generator, size: float) -> Polygon:
    """Large open plans, 7 to 15 m: a hall, an L or an irregular rectilinear plan."""
    s = max(1.0, size * 0.85)
    kind = rng.choice(["rect", "L", "multi"], p=[0.4, 0.3, 0.3])
    w = _snap(min(MAX_EXTENT_M, rng.uniform(7.0, 13.0) * s))
    d = _snap(min(MAX_EXTENT_M, rng.uniform(5.0, 10.0) * s))
    poly: Any = box(0, 0, w, d)
    if kind == "L":
        poly = poly.difference(
            box(w - _snap(w * rng.uniform(0.3, 0.55)), d - _snap(d * rng.uniform(0.3, 0.55)), w + 1, d + 1)
        )
    elif kind == "multi":
        for _ in range(int(rng.integers(1, 4))):
            ew, ed = _snap(rng.uniform(1.5, 0.4 * w)), _snap(rng.uniform(1.0, 0.35 * d))
            corner = int(rng.integers(4))
            x = 0.0 if corner in (0, 3) else w - ew
            y = 0.0 if corner in (0, 1) else d - ed
            cand = poly.difference(
                box(x - 1 * (x == 0), y - 1 * (y == 0), x + ew + (x > 0), y + ed + (y > 0))
            )
            if cand.geom_type == "Polygon" and not cand.interiors:
                poly = cand
    return poly


_SHAPES = {
    "rectangle": _shape_rectangle,
    "L": _shape_L,
    "T": _shape_T,
    "U": _shape_U,
    "manhattan": _shape_manhattan,
    "non_manhattan": _shape_non_manhattan,
    "open_space": _shape_open_space,
}


def is_manhattan(polygon: np.ndarray, tol_deg: float = MANHATTAN_TOL_DEG) -> bool:
    """True when every wall is parallel or perpendicular to the first (within ``tol_deg``)."""
    p = geometry.clean_polygon(np.asarray(polygon, dtype=np.float64))
    e = np.roll(p, -1, axis=0) - p
    ang = np.degrees(np.arctan2(e[:, 1], e[:, 0]))
    rel = np.mod(ang - ang[0], 90.0)
    return bool(np.all(np.minimum(rel, 90.0 - rel) <= tol_deg))


def _shape_ok(poly: Any, room_type: str) -> np.ndarray | None:
    """The cleaned CCW vertex array of a valid room shape, or None."""
    if poly.geom_type != "Polygon" or not poly.is_valid or poly.interiors or poly.area < 2.0:
        return None
    minx, miny, maxx, maxy = poly.bounds
    if max(maxx - minx, maxy - miny) > MAX_EXTENT_M + 1e-6:
        return None
    pts = geometry.clean_polygon(np.asarray(poly.exterior.coords)[:-1], tol=1e-6, angle_tol=1e-4)
    if len(pts) < 3:
        return None
    e = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    if e.min() < 0.3:  # no slivers of wall
        return None
    inner = poly.buffer(-WALL_CLEARANCE_M - 0.05)
    if inner.is_empty or inner.geom_type != "Polygon":  # no part of the room narrower than ~0.7 m
        return None
    try:
        geometry.validate_polygon(pts, camera_inside=False)
    except ValueError:
        return None
    if room_type == "non_manhattan" and is_manhattan(pts, tol_deg=8.0):
        return None
    if room_type in ("rectangle", "L", "T", "U", "manhattan", "open_space") and not is_manhattan(pts):
        return None
    expect = {"rectangle": 4, "L": 6, "T": 8, "U": 8}
    if room_type in expect and len(pts) != expect[room_type]:
        return None
    if room_type == "manhattan" and len(pts) < 6:
        return None
    return pts


# --------------------------------------------------------------------------------------
# Camera, doors and windows, furniture, lamps
# --------------------------------------------------------------------------------------
def _sample_inside(
    rng: np.random.Generator, region: Any, centred: bool, n_try: int = 64
) -> np.ndarray | None:
    minx, miny, maxx, maxy = region.bounds
    if centred:
        c = region.centroid if region.contains(region.centroid) else region.representative_point()
        spread = 0.18 * np.array([maxx - minx, maxy - miny])
        cand = np.array([c.x, c.y]) + rng.normal(0.0, 1.0, (n_try, 2)) * spread
    else:
        cand = rng.uniform([minx, miny], [maxx, maxy], (n_try, 2))
    inside = shapely.contains_xy(region, cand[:, 0], cand[:, 1])
    return cand[np.argmax(inside)] if inside.any() else None


def _place_camera(rng: np.random.Generator, poly: Any, centred_p: float) -> np.ndarray:
    inner = poly.buffer(-WALL_CLEARANCE_M - 0.02)
    for _ in range(4):
        p = _sample_inside(rng, inner, centred=bool(rng.random() < centred_p))
        if p is not None:
            return p
    return np.array(inner.representative_point().coords[0])


def _features(
    rng: np.random.Generator, pts: np.ndarray, hc: float, room_type: str
) -> tuple[WallFeature, ...]:
    """Doors and windows on the walls, never overlapping, away from the corners."""
    e = np.roll(pts, -1, axis=0) - pts
    lengths = np.linalg.norm(e, axis=1)
    busy: list[list[tuple[float, float]]] = [[] for _ in pts]
    out: list[WallFeature] = []
    big = room_type == "open_space"

    def place(kind: str, width: float, z0: float, z1: float, variant: int) -> None:
        cand = np.flatnonzero(lengths >= width + 0.3)
        if not len(cand):
            return
        for _ in range(8):
            i = int(rng.choice(cand, p=lengths[cand] / lengths[cand].sum()))
            s0 = rng.uniform(0.12, lengths[i] - width - 0.12)
            if all(s0 + width + 0.15 < a or s0 > b + 0.15 for a, b in busy[i]):
                busy[i].append((s0, s0 + width))
                out.append(WallFeature(kind, i, s0 / lengths[i], (s0 + width) / lengths[i], z0, z1, variant))
                return

    n_doors = 1 + int(rng.random() < 0.5) + int(rng.random() < 0.2) + 2 * big
    for _ in range(n_doors):
        z1 = min(hc - 0.12, rng.uniform(2.0, 2.15))
        place("door", rng.uniform(0.75, 0.95), 0.0, z1, int(rng.choice([0, 2, 4], p=[0.3, 0.2, 0.5])))
    n_open = int(rng.random() < 0.3) + int(big and rng.random() < 0.6)
    for _ in range(n_open):
        place("opening", rng.uniform(0.8, 1.6), 0.0, min(hc - 0.1, rng.uniform(2.0, 2.3)), 0)
    if rng.random() < 0.12 + 0.2 * big:
        place("glass_door", rng.uniform(1.4, 2.4), 0.0, min(hc - 0.12, rng.uniform(2.0, 2.2)), 0)
    n_win = int(rng.choice([0, 1, 2, 3, 4], p=[0.15, 0.35, 0.3, 0.14, 0.06])) + 2 * big
    for _ in range(n_win):
        z0 = rng.uniform(0.45, 1.1)
        z1 = min(hc - rng.uniform(0.15, 0.45), z0 + rng.uniform(0.9, 1.7))
        if z1 - z0 < 0.5:
            continue
        width = rng.uniform(0.6, 2.4)
        place("window", width, z0, z1, int(rng.integers(0, 6)))
    return tuple(out)


def _open_some_doors(rng: np.random.Generator, features: tuple[WallFeature, ...],
                     share: float) -> tuple[WallFeature, ...]:
    """Each door open with probability ``share``: an opening (variant 1, a lit room behind
    it) in the door's place, the same width and height. In the unfurnished homes of ZInD
    most doors stand open, and the floor of the next room shows through them; the layout
    closes across the doorway, as its annotators draw it."""
    draws = rng.random(len(features))
    return tuple(replace(f, kind="opening", variant=1) if f.kind == "door" and u < share else f
                 for f, u in zip(features, draws, strict=True))


_FURNITURE = {  # kind: (width, depth, height) ranges in metres, and relative frequency
    "sofa": ((1.5, 2.4), (0.8, 1.0), (0.7, 0.9), 0.22),
    "bed": ((1.3, 2.0), (1.9, 2.2), (0.45, 0.65), 0.14),
    "cabinet": ((0.8, 2.5), (0.45, 0.65), (0.8, 0.95), 0.28),
    "wardrobe": ((0.8, 1.8), (0.4, 0.65), (1.7, 2.2), 0.16),
    "stand": ((0.9, 1.9), (0.35, 0.5), (0.4, 0.6), 0.2),
}
_KINDS = tuple(_FURNITURE)
_KIND_P = np.array([v[3] for v in _FURNITURE.values()])


def _furniture(
    rng: np.random.Generator,
    pts: np.ndarray,
    poly: Any,
    cam: np.ndarray,
    features: tuple[WallFeature, ...],
    hc: float,
    big: bool,
) -> tuple[Box, ...]:
    """Boxes standing against the walls, clear of the camera, the doors and each other."""
    e = np.roll(pts, -1, axis=0) - pts
    lengths = np.linalg.norm(e, axis=1)
    unit = e / lengths[:, None]
    normal = np.stack([-unit[:, 1], unit[:, 0]], 1)  # into the room (CCW)
    keep_clear = []  # door swing areas
    for f in features:
        if f.kind not in ("window", "picture"):
            a = pts[f.edge] + unit[f.edge] * (f.f0 * lengths[f.edge] - 0.1)
            b = pts[f.edge] + unit[f.edge] * (f.f1 * lengths[f.edge] + 0.1)
            keep_clear.append(Polygon([a, b, b + normal[f.edge] * 0.8, a + normal[f.edge] * 0.8]))
    inner = poly.buffer(-0.005)
    camera = Point(cam)
    placed: list[Polygon] = []
    boxes: list[Box] = []
    n = int(rng.choice([0, 1, 2, 3, 4], p=[0.15, 0.25, 0.27, 0.21, 0.12])) + 2 * big
    for _ in range(n):
        kind = str(rng.choice(_KINDS, p=_KIND_P / _KIND_P.sum()))
        (w0, w1), (d0, d1), (h0, h1), _ = _FURNITURE[kind]
        w, d, h = rng.uniform(w0, w1), rng.uniform(d0, d1), min(rng.uniform(h0, h1), hc - 0.15)
        rgb = FURNITURE_PALETTE[rng.integers(len(FURNITURE_PALETTE))] * rng.uniform(0.85, 1.1)
        for _ in range(10):
            cand = np.flatnonzero(lengths >= w + 0.1)
            if not len(cand):
                break
            i = int(rng.choice(cand, p=lengths[cand] / lengths[cand].sum()))
            s0 = rng.uniform(0.05, lengths[i] - w - 0.05)
            a = pts[i] + unit[i] * s0 + normal[i] * 0.02
            fp = np.array([a, a + unit[i] * w, a + unit[i] * w + normal[i] * d, a + normal[i] * d])
            bp = Polygon(fp)
            if not inner.contains(bp) or bp.distance(camera) < 0.6:
                continue
            if any(bp.intersects(k) for k in keep_clear) or any(bp.distance(q) < 0.05 for q in placed):
                continue
            blocked = False
            for f in features:  # nothing taller than a window sill in front of a window
                if f.kind == "window" and f.edge == i and h > f.z0 - 0.05:
                    if not (s0 + w < f.f0 * lengths[i] or s0 > f.f1 * lengths[i]):
                        blocked = True
            if blocked:
                continue
            placed.append(bp)
            boxes.append(
                Box(fp, float(h), kind, tuple(float(c) for c in np.clip(rgb, 0, 1)), int(rng.integers(0, 4)))
            )
            break
    return tuple(boxes)


# kind: (width, depth, height) ranges (m), placement ("wall": backed against a wall, "free":
# in the open room), relative frequency. Tables and islands are solid boxes (their legs and
# the floor under them are not modelled).
_HOME_KINDS = {
    "kitchen_run": ((1.8, 4.2), (0.58, 0.66), (0.86, 0.94), "wall", 0.22),
    "island": ((1.2, 2.4), (0.8, 1.1), (0.86, 0.94), "free", 0.06),
    "sofa": ((1.6, 2.6), (0.8, 1.0), (0.7, 0.9), "wall", 0.14),
    "bed": ((1.3, 2.0), (1.9, 2.2), (0.45, 0.65), "wall", 0.08),
    "table": ((0.8, 1.8), (0.7, 1.0), (0.72, 0.78), "free", 0.1),
    "shelf": ((0.6, 1.4), (0.28, 0.4), (1.2, 2.0), "wall", 0.14),
    "stand": ((0.9, 1.9), (0.35, 0.5), (0.4, 0.6), "wall", 0.12),
    "rug": ((1.4, 3.0), (1.0, 2.2), (0.01, 0.015), "free", 0.14),
}
CLUTTER = ("basic", "home")
HOME_CLUTTER_MEAN = 4.0  # extra objects per room (home clutter), matched on the ZInD sample


def _home_clutter(
    rng: np.random.Generator, pts: np.ndarray, poly: Any, cam: np.ndarray, features: tuple[WallFeature, ...],
    hc: float, big: bool, taken: tuple[Box, ...],
) -> tuple[tuple[Box, ...], tuple[WallFeature, ...]]:
    """What furnished homes add: kitchen runs and islands, sofas, beds, tables, shelves, rugs, pictures.

    Returns extra boxes (clear of the camera, the door swings, the windows and ``taken``) and
    picture features (hanging between 1.1 and 2.0 m, never over another feature).
    """
    e = np.roll(pts, -1, axis=0) - pts
    lengths = np.linalg.norm(e, axis=1)
    unit = e / lengths[:, None]
    normal = np.stack([-unit[:, 1], unit[:, 0]], 1)
    keep_clear = []
    for f in features:
        if f.kind in ("door", "glass_door", "opening"):
            a = pts[f.edge] + unit[f.edge] * (f.f0 * lengths[f.edge] - 0.1)
            b = pts[f.edge] + unit[f.edge] * (f.f1 * lengths[f.edge] + 0.1)
            keep_clear.append(Polygon([a, b, b + normal[f.edge] * 0.8, a + normal[f.edge] * 0.8]))
    inner = poly.buffer(-0.005)
    free_region = poly.buffer(-0.5)
    camera = Point(cam)
    placed = [Polygon(b.footprint) for b in taken]
    kinds = tuple(_HOME_KINDS)
    p = np.array([v[4] for v in _HOME_KINDS.values()])
    n = int(rng.poisson(HOME_CLUTTER_MEAN * (1.6 if big else 1.0)))
    boxes: list[Box] = []
    for _ in range(n):
        kind = str(rng.choice(kinds, p=p / p.sum()))
        (w0, w1), (d0, d1), (h0, h1), where, _ = _HOME_KINDS[kind]
        w, d, h = rng.uniform(w0, w1), rng.uniform(d0, d1), min(rng.uniform(h0, h1), hc - 0.15)
        rgb = FURNITURE_PALETTE[rng.integers(len(FURNITURE_PALETTE))] * rng.uniform(0.8, 1.15)
        if kind == "rug":
            rgb = np.clip(rng.uniform(0.2, 0.8, 3), 0, 1)
        for _ in range(10):
            if where == "wall":
                cand = np.flatnonzero(lengths >= w + 0.1)
                if not len(cand):
                    break
                i = int(rng.choice(cand, p=lengths[cand] / lengths[cand].sum()))
                s0 = rng.uniform(0.05, lengths[i] - w - 0.05)
                a = pts[i] + unit[i] * s0 + normal[i] * 0.02
                fp = np.array([a, a + unit[i] * w, a + unit[i] * w + normal[i] * d, a + normal[i] * d])
            else:
                if free_region.is_empty:
                    break
                c = _sample_inside(rng, free_region, centred=False)
                if c is None:
                    continue
                ang = float(rng.uniform(0, np.pi)) if rng.random() < 0.3 else float(np.arctan2(e[0, 1], e[0, 0]))
                u, v = np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])
                fp = np.array([c - u * w / 2 - v * d / 2, c + u * w / 2 - v * d / 2, c + u * w / 2 + v * d / 2,
                               c - u * w / 2 + v * d / 2])
            bp = Polygon(fp)
            clear = 0.35 if kind == "rug" else 0.7
            if not inner.contains(bp) or bp.distance(camera) < clear:
                continue
            if kind != "rug" and (any(bp.intersects(q) for q in keep_clear)
                                  or any(bp.distance(q) < 0.05 for q in placed)):
                continue
            if where == "wall" and kind != "rug":
                if any(f.kind == "window" and f.edge == i and h > f.z0 - 0.05
                       and not (s0 + w < f.f0 * lengths[i] or s0 > f.f1 * lengths[i]) for f in features):
                    continue
            if kind != "rug":
                placed.append(bp)
            boxes.append(Box(fp, float(h), kind, tuple(float(c) for c in np.clip(rgb, 0, 1)),
                             int(rng.integers(0, 4))))
            break
    # pictures: on free wall stretches, above furniture height
    pics: list[WallFeature] = []
    busy = [[(f.f0 * lengths[f.edge] - 0.15, f.f1 * lengths[f.edge] + 0.15) for f in features if f.edge == i]
            for i in range(len(pts))]
    for _ in range(int(rng.poisson(1.2))):
        w = rng.uniform(0.4, 1.2)
        cand = np.flatnonzero(lengths >= w + 0.6)
        if not len(cand):
            break
        i = int(rng.choice(cand))
        s0 = rng.uniform(0.3, lengths[i] - w - 0.3)
        if any(not (s0 + w < a or s0 > b) for a, b in busy[i]):
            continue
        z0 = rng.uniform(1.1, 1.5)
        z1 = min(hc - 0.2, z0 + rng.uniform(0.35, 0.9))
        if z1 - z0 < 0.25:
            continue
        busy[i].append((s0 - 0.1, s0 + w + 0.1))
        pics.append(WallFeature("picture", i, s0 / lengths[i], (s0 + w) / lengths[i], z0, z1, 0))
    # boxes stand in front of the pictures' walls only when lower than the picture
    return tuple(boxes), tuple(pics)


def _lamps(rng: np.random.Generator, poly: Any, big: bool) -> np.ndarray:
    n = int(rng.choice([0, 1, 2, 3], p=[0.12, 0.6, 0.18, 0.1])) + 2 * big
    region = poly.buffer(-0.6)
    if region.is_empty:
        region = poly
    out = []
    for j in range(n):
        p = _sample_inside(rng, region, centred=j == 0)
        if p is not None:
            out.append(p)
    return np.array(out).reshape(-1, 2)


# --------------------------------------------------------------------------------------
# The generator
# --------------------------------------------------------------------------------------
def _rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    return p @ np.array([[c, -s], [s, c]]).T


@dataclass(frozen=True)
class BankRef:
    """What the room generator needs to know of an appearance bank (small, picklable)."""

    path: str
    key: str
    n_walls: int
    n_floors: int
    n_ceilings: int
    n_doors: int
    n_windows: int
    wall_lengths: tuple[float, ...]
    ratio: float = 0.8


def _real_look(rng: np.random.Generator, ref: BankRef, n_edges: int,
               features: tuple[WallFeature, ...]) -> RealLook | None:
    """Draw which real textures a room wears (``None``: a procedural room, probability ``1 - ratio``)."""
    if rng.random() >= ref.ratio:
        return None
    same = rng.random() < 0.75  # most rooms have one paint on every wall
    first = int(rng.integers(ref.n_walls))
    walls = []
    for _ in range(n_edges):
        w = first if same else int(rng.integers(ref.n_walls))
        walls.append((w, -float(rng.uniform(0.0, 2.0 * ref.wall_lengths[w]))))
    floor = int(rng.integers(ref.n_floors)) if ref.n_floors and rng.random() < 0.9 else -1
    ceiling = int(rng.integers(ref.n_ceilings)) if ref.n_ceilings and rng.random() < 0.8 else -1
    feats = []
    for f in features:
        pool = ref.n_doors if f.kind in ("door", "glass_door") else ref.n_windows if f.kind == "window" else 0
        feats.append(int(rng.integers(pool)) if pool and rng.random() < 0.7 else -1)
    return RealLook(ref.path, tuple(walls), floor, ceiling, tuple(feats), float(rng.uniform(0.85, 1.15)))


def generate_room(
    rng: np.random.Generator,
    profile: str = "default",
    furniture: bool = True,
    room_types: Sequence[str] | None = None,
    appearance: BankRef | None = None,
    clutter: str = "basic",
    open_doors: float = 0.0,
    ceiling: tuple[float, float] | None = None,
) -> tuple[Room, dict[str, Any]]:
    """Draw one room from ``rng``: a :class:`~u2rle.data.render.Room` and its metadata.

    Independent child generators (``rng.spawn``) draw the geometry, the openings, the
    furniture and the appearance, so ``furniture=False`` gives the same room, empty.
    With ``appearance``, a fifth child draws the real textures (:class:`RealLook`), so a
    room's geometry does not depend on the bank. ``clutter="home"`` adds what furnished
    homes hold (:func:`_home_clutter`, ceiling fans, brighter windows) from a sixth child.
    ``open_doors``: the share of doors that stand open onto a lit neighbouring room
    (:func:`_open_some_doors`, a seventh child), the layout closing across the doorway.
    ``ceiling``: ``(lo, hi)`` metres, the ceiling height drawn uniformly there by an eighth
    child instead of the default mixture (the default's draws are still made, so the camera,
    the shape and everything else stay those of the same room).
    """
    if clutter not in CLUTTER:
        raise ValueError(f"unknown clutter {clutter!r}; choose one of {', '.join(CLUTTER)}")
    prof = _profile(profile)
    geo, feat, furn, look = rng.spawn(4)
    (real_rng,) = rng.spawn(1)
    (home_rng,) = rng.spawn(1)
    (door_rng,) = rng.spawn(1)
    types = list(room_types) if room_types else list(ROOM_TYPES)
    p = np.array([prof.mix[t] for t in types])
    room_type = str(geo.choice(types, p=p / p.sum()))
    pts = None
    for _ in range(200):
        pts = _shape_ok(_SHAPES[room_type](geo, prof.size), room_type)
        if pts is not None:
            break
    if pts is None:  # pragma: no cover - the shapes above always succeed well before this
        raise RuntimeError(f"could not draw a {room_type} room")
    shape = Polygon(pts)
    cam_h = float(geo.uniform(*CAMERA_HEIGHT_M))
    hc = float(geo.uniform(2.35, 2.8) if geo.random() < 0.7 else geo.uniform(2.8, CEILING_HEIGHT_M[1]))
    hc = max(hc, CEILING_HEIGHT_M[0])
    if ceiling is not None:
        (height_rng,) = rng.spawn(1)
        hc = float(height_rng.uniform(*ceiling))
    cam = _place_camera(geo, shape, prof.centred)
    angle = float(geo.uniform(-np.pi, np.pi))

    features = _features(feat, pts, hc, room_type)
    if open_doors > 0:
        features = _open_some_doors(door_rng, features, open_doors)
    boxes = _furniture(furn, pts, shape, cam, features, hc, room_type == "open_space")
    lamps = _lamps(furn, shape, room_type == "open_space")
    style = random_style(look)
    if clutter == "home":
        extra, pictures = _home_clutter(home_rng, pts, shape, cam, features, hc, room_type == "open_space", boxes)
        boxes, features = boxes + extra, features + pictures
        style = replace(style, window_gain=float(home_rng.uniform(1.2, 1.8)),
                        fans=int(home_rng.random() < 0.35 and len(lamps) > 0),
                        fan_blades=int(home_rng.choice([3, 4, 5])))
    # floor texture frame: planks along one of the room's walls (the longest), in either direction
    e = np.roll(pts, -1, axis=0) - pts
    longest = int(np.argmax(np.linalg.norm(e, axis=1)))
    tex_angle = float(np.arctan2(e[longest, 1], e[longest, 0])) + angle + look.integers(0, 2) * np.pi / 2
    c, s = np.cos(tex_angle), np.sin(tex_angle)
    tex_frame = np.array([[c, s], [-s, c]])  # world -> plank frame (rotation by -tex_angle)

    def world(q: np.ndarray) -> np.ndarray:
        return _rotate(np.asarray(q, dtype=np.float64) - cam, angle)

    polygon = geometry.validate_polygon(world(pts), name=f"synthetic {room_type} room")
    if len(polygon) != len(pts):  # pragma: no cover - rotation keeps a clean polygon clean
        raise RuntimeError("room polygon changed while moving it to the camera frame")
    room = Room(
        polygon=polygon,
        camera_height=cam_h,
        ceiling_height=hc,
        features=features,
        boxes=tuple(Box(world(b.footprint), b.height, b.kind, b.rgb, b.variant) for b in boxes)
        if furniture
        else (),
        lights=world(lamps).reshape(-1, 2),
        style=style,
        tex_frame=tex_frame,
        seed=int(look.integers(0, 2**31 - 1)),
        real=None if appearance is None else _real_look(real_rng, appearance, len(polygon), features),
    )
    meta = {
        "source": "synthetic",
        "generator": GENERATOR_VERSION,
        "room_type": room_type,
        "profile": prof.name,
        "n_corners": int(len(polygon)),
        "manhattan": is_manhattan(polygon),
        "area_m2": float(abs(geometry.polygon_area(polygon))),
        "n_doors": sum(f.kind in ("door", "glass_door") for f in features),
        "n_openings": sum(f.kind == "opening" for f in features),
        "n_windows": sum(f.kind == "window" for f in features),
        "n_pictures": sum(f.kind == "picture" for f in features),
        "furniture": [b.kind for b in room.boxes],
        "floor": style.floor_kind,
        "appearance": None if room.real is None else appearance.key,
    }
    return room, meta


def _profile(profile: str) -> Profile:
    if profile not in PROFILES:
        raise ValueError(f"unknown synthetic profile {profile!r}; choose one of {', '.join(PROFILES)}")
    return PROFILES[profile]


# --------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SyntheticRender:
    """The picklable ``render`` of a synthetic sample: ``width -> uint8 RGB (width/2, width, 3)``.

    With ``cache_dir`` the image is read from / written to ``cache_dir/<key>-<width>.png``,
    ``key`` hashing every generation parameter and the generator / renderer versions.
    """

    room: Room
    key: str
    cache_dir: str | None = None
    degrade: bool = True
    camera: str = "basic"

    def cache_path(self, width: int) -> Path | None:
        if self.cache_dir is None:
            return None
        digest = hashlib.sha256(f"{self.key}|{RENDER_VERSION}|w={width}".encode()).hexdigest()[:32]
        return Path(self.cache_dir) / f"{digest}.png"

    def __call__(self, width: int) -> np.ndarray:
        width = check_width(width)
        path = self.cache_path(width)
        if path is not None and path.is_file():
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is not None and img.shape == (width // 2, width, 3):
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if self.camera == "real" and self.degrade:
            from u2rle.data.photometric import PhotometricConfig, photometric

            img = render_room(self.room, width, degrade=False)
            img = photometric(img, np.random.default_rng([self.room.seed, width, 7]), PhotometricConfig())
        else:
            img = render_room(self.room, width, degrade=self.degrade)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
            cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            os.replace(tmp, path)
        return img

    def labels(self, width: int, furniture: bool = False) -> np.ndarray:
        """The label map (0 ceiling, 1 wall, 2 floor; 3 furniture when asked)."""
        return render_room(self.room, width, layers="labels_furniture" if furniture else "labels")


class SyntheticDataset(SampleList):
    """A lazy list of synthetic rooms: ``__getitem__`` builds the :class:`LayoutSample`."""

    def __init__(
        self,
        n: int,
        seed: int,
        profile: str,
        split: str,
        furniture: bool,
        cache_dir: str | None,
        degrade: bool,
        room_types: tuple[str, ...] | None,
        far_frac: float = 0.0,
        appearance: BankRef | None = None,
        appearance_rooms: tuple[str, ...] = (),
        camera: str = "basic",
        clutter: str = "basic",
        open_doors: float = 0.0,
        ceiling: tuple[float, float] | None = None,
    ) -> None:
        extra = f" appearance={appearance.key} ratio={appearance.ratio}" if appearance else ""
        super().__init__((), description=f"synthetic {profile} {split} seed={seed}{extra}"
                         + (f" far_frac={far_frac:g}" if far_frac else "")
                         + (f" open_doors={open_doors:g}" if open_doors else "")
                         + (f" ceiling={ceiling[0]:g}:{ceiling[1]:g}" if ceiling else ""))
        self.ceiling = ceiling
        self.appearance, self.appearance_rooms, self.camera = appearance, appearance_rooms, camera
        self.clutter, self.open_doors = clutter, float(open_doors)
        self.n, self.seed, self.profile, self.split = n, seed, profile, split
        self.far_frac = float(far_frac)
        self.stream = STREAMS[split]
        self.furniture, self.cache_dir, self.degrade, self.room_types = (
            furniture,
            cache_dir,
            degrade,
            room_types,
        )
        self._rooms: dict[int, tuple[Room, dict[str, Any]]] = {}  # generated rooms, this process only

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_rooms"] = {}  # cheap to regenerate; keep pickles small
        return state

    def __len__(self) -> int:
        return self.n

    def name(self, index: int) -> str:
        prefix = "synthetic" if self.profile == "default" else f"synthetic-{self.profile}"
        return f"{prefix}-s{self.seed}-{self.split}-{index:06d}"

    def room(self, index: int) -> tuple[Room, dict[str, Any]]:
        """The room spec and metadata of sample ``index`` (no rendering; cached per process)."""
        hit = self._rooms.get(index)
        if hit is None:
            rng = np.random.default_rng([self.seed, self.stream, index])
            hit = generate_room(rng, self.room_profile(index), self.furniture, self.room_types, self.appearance,
                                self.clutter, self.open_doors, self.ceiling)
            if len(self._rooms) >= ROOM_CACHE_SIZE:
                self._rooms.pop(next(iter(self._rooms)))
            self._rooms[index] = hit
        room, meta = hit
        return room, dict(meta, furniture=list(meta["furniture"]))

    def room_profile(self, index: int) -> str:
        """The profile room ``index`` is drawn from: ``"far"`` for a ``far_frac`` share of the
        indices (a draw of its own, ``default_rng([seed, stream, index, FAR_DRAW_STREAM])``,
        so the rooms themselves are those of the plain profiles), else ``profile``."""
        if self.far_frac <= 0:
            return self.profile
        u = np.random.default_rng([self.seed, self.stream, index, FAR_DRAW_STREAM]).random()
        return "far" if u < self.far_frac else self.profile

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        i = int(index)
        if i < 0:
            i += self.n
        if not 0 <= i < self.n:
            raise IndexError(f"synthetic index {index} out of range for {self.n} samples")
        room, meta = self.room(i)
        params = {
            "generator": GENERATOR_VERSION,
            "seed": self.seed,
            "stream": self.stream,
            "index": i,
            "profile": meta["profile"],
            "furniture": self.furniture,
            "degrade": self.degrade,
            "room_types": list(self.room_types) if self.room_types else None,
        }
        if self.appearance is not None:
            params.update(appearance=self.appearance.key, appearance_ratio=self.appearance.ratio)
        if self.camera != "basic":
            params["camera"] = self.camera
        if self.clutter != "basic":
            params["clutter"] = self.clutter
        if self.open_doors:
            params["open_doors"] = self.open_doors
        if self.ceiling:
            params["ceiling"] = list(self.ceiling)
        key = json.dumps(params, sort_keys=True)
        meta.update(split=self.split, index=i, seed=self.seed)
        return LayoutSample(
            image_path=None,
            camera_height_m=room.camera_height,
            ceiling_height_m=room.ceiling_height,
            polygon_m=room.polygon,
            occluders_m=(),
            name=self.name(i),
            render=SyntheticRender(room, key, self.cache_dir, self.degrade, self.camera),
            meta=meta,
        )


def open_synthetic(
    n: int = 1000,
    seed: int = 0,
    profile: str = "default",
    split: str | None = None,
    val_size: int | None = None,
    test_size: int | None = None,
    furniture: bool = True,
    cache_dir: str | Path | None = None,
    degrade: bool = True,
    room_types: Sequence[str] | str | None = None,
    far_frac: float = 0.0,
    appearance: str | None = None,
    appearance_ratio: float = 0.8,
    appearance_split: str = "train",
    appearance_rooms: Sequence[str] | str | None = None,
    appearance_cache: str | Path | None = None,
    holdout: str | None = None,
    camera: str = "basic",
    clutter: str = "basic",
    open_doors: float = 0.0,
    ceiling: str | Sequence[float] | None = None,
) -> SyntheticDataset:
    """The synthetic dataset (lazy).

    Args:
        n: number of training rooms (split ``None`` / ``"train"``).
        seed: dataset seed; sample identity is ``(seed, split stream, index)``.
        profile: ``"default"`` (ZInD-like wall distances) or ``"far"`` (distant walls).
        split: ``None`` or ``"train"`` -> ``n`` rooms; ``"val"`` / ``"test"`` -> their own
            streams with ``val_size`` / ``test_size`` rooms (default ``max(4, n // 8)``).
        furniture: put furniture boxes in front of the walls (ground truth unchanged).
        cache_dir: cache rendered images there (PNG, keyed by the generation parameters,
            the width and the renderer version).
        degrade: apply the camera model (noise, blur, JPEG, nadir shadow).
        room_types: restrict the mix to these types (a sequence, or a string joined by ``+``).
        far_frac: draw this fraction of the rooms (in every split) from the ``"far"``
            profile instead of ``profile``, chosen per index by a draw of its own (so
            ``far_frac=0`` gives exactly the plain profile's rooms and a far room is the
            ``"far"`` profile's room of the same index); ``meta["profile"]`` says which.
        appearance: a real source for an appearance bank (:mod:`u2rle.data.appearance`),
            ``zind:PATH`` or ``horizonnet:PATH``, its own options joined by ``;``
            (``zind:PATH;split_seed=2;selection=all``).
        appearance_ratio: share of rooms that wear real textures (the rest procedural).
        appearance_split: the source split the bank is cut from (``train``, default;
            ``val``, ``test`` or ``all``).
        appearance_rooms: only these source rooms (``+``-joined room ids, see
            :func:`u2rle.data.appearance.room_id`).
        appearance_cache: bank cache folder (default ``$U2RLE_APPEARANCE_CACHE`` or
            ``~/.cache/u2rle/appearance``).
        holdout: a data spec whose ``test`` rooms the bank must not contain: opening
            fails with :class:`u2rle.data.appearance.AppearanceLeak` when it does.
        camera: ``"basic"`` (the renderer's camera model) or ``"real"`` (the fuller model
            of :mod:`u2rle.data.photometric`).
        clutter: ``"basic"`` (the furniture above) or ``"home"`` (plus kitchen runs and
            islands, sofas, beds, tables, shelves, rugs, pictures, ceiling fans and brighter
            windows; ground truth unchanged). Needs ``furniture=True``.
        open_doors: the share of doors that stand open onto a lit neighbouring room, its
            floor showing through the doorway (0, the default: every door closed); the
            layout closes across the doorway.
        ceiling: ``"LO:HI"`` (or a pair), ceiling heights in metres drawn uniformly in
            ``[LO, HI]`` instead of the default mixture (70 % in 2.35–2.8 m, the rest up to
            3.5 m); everything else about each room stays as drawn without it.
    """
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    _profile(profile)
    if split is None:
        split = "train"
    if split not in STREAMS:
        raise ValueError(f"unknown split {split!r}; choose one of None, {', '.join(STREAMS)}")
    if isinstance(room_types, str):
        room_types = tuple(t for t in room_types.replace("|", "+").split("+") if t)
    if room_types is not None:
        room_types = tuple(room_types)
        bad = [t for t in room_types if t not in ROOM_TYPES]
        if bad or not room_types:
            raise ValueError(f"unknown room types {bad or room_types}; choose from {', '.join(ROOM_TYPES)}")
    if isinstance(far_frac, bool) or not isinstance(far_frac, (int, float)) or not 0.0 <= far_frac <= 1.0:
        raise ValueError(f"far_frac must be a number in [0, 1], got {far_frac!r}")
    size = {"train": n, "val": val_size, "test": test_size}[split]
    if size is None:
        size = max(4, int(n) // 8)
    if clutter not in CLUTTER:
        raise ValueError(f"unknown clutter {clutter!r}; choose one of {', '.join(CLUTTER)}")
    if camera not in ("basic", "real"):
        raise ValueError(f"camera must be 'basic' or 'real', got {camera!r}")
    if isinstance(open_doors, bool) or not isinstance(open_doors, (int, float)) or not 0.0 <= open_doors <= 1.0:
        raise ValueError(f"open_doors must be a number in [0, 1], got {open_doors!r}")
    ceiling_range = None if ceiling is None else _ceiling_range(ceiling)
    ref, bank_rooms = None, ()
    if appearance is not None:
        ref, bank_rooms = _bank_ref(appearance, appearance_ratio, appearance_split, appearance_rooms,
                                    appearance_cache, holdout)
    elif holdout is not None or appearance_rooms is not None:
        raise ValueError("holdout and appearance_rooms need an appearance source (appearance=zind:PATH)")
    return SyntheticDataset(
        int(size),
        int(seed),
        profile,
        split,
        bool(furniture),
        None if cache_dir is None else str(cache_dir),
        bool(degrade),
        room_types,
        float(far_frac),
        ref,
        bank_rooms,
        camera,
        clutter,
        float(open_doors),
        ceiling_range,
    )


def _ceiling_range(value: str | Sequence[float]) -> tuple[float, float]:
    """``"LO:HI"`` or ``(lo, hi)`` as a checked ceiling-height range in metres."""
    try:
        lo, hi = (float(v) for v in (value.split(":") if isinstance(value, str) else value))
    except (TypeError, ValueError):
        raise ValueError(f"ceiling must be 'LO:HI' in metres (e.g. 2.2:2.6), got {value!r}") from None
    low = CAMERA_HEIGHT_M[1] + 0.3  # the highest camera keeps 0.3 m below the ceiling
    if not low <= lo <= hi <= 2 * CEILING_HEIGHT_M[1]:
        raise ValueError(f"ceiling {value!r}: need {low:g} <= LO <= HI <= {2 * CEILING_HEIGHT_M[1]:g} m")
    return lo, hi


def _bank_ref(source: str, ratio: float, split: str, rooms: Sequence[str] | str | None,
              cache_dir: str | Path | None, holdout: str | None) -> tuple[BankRef, tuple[str, ...]]:
    from u2rle.data.appearance import WALL_PX_PER_M, check_disjoint, open_bank, parse_source

    if not 0.0 <= float(ratio) <= 1.0:
        raise ValueError(f"appearance_ratio must be in [0, 1], got {ratio!r}")
    if split not in ("train", "val", "test", "all"):
        raise ValueError(f"appearance_split must be train, val, test or all, got {split!r}")
    if isinstance(rooms, str):
        rooms = tuple(r for r in rooms.split("+") if r)
    bank, path = open_bank(source, split, tuple(rooms) if rooms else None, cache_dir)
    if holdout is not None:
        check_disjoint(bank.rooms, parse_source(holdout), "test")
    ref = BankRef(str(path), bank.key, len(bank.walls), len(bank.floors), len(bank.ceilings), len(bank.doors),
                  len(bank.windows), tuple(w.shape[1] / WALL_PX_PER_M for w in bank.walls), float(ratio))
    return ref, bank.rooms


# --------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------
def export(
    out_dir: str | Path,
    n: int,
    seed: int = 0,
    width: int = 1024,
    fmt: str = "u2rle",
    profile: str = "default",
    split: str | None = None,
    image_format: str = "png",
    furniture: bool = True,
) -> int:
    """Write ``n`` synthetic rooms (of ``split``) to ``out_dir``; returns how many.

    ``fmt="u2rle"``: ``img/NAME.png`` (or ``.jpg`` with ``image_format="jpg"``) and
    ``label/NAME.json`` holding ``polygon_m``, ``camera_height_m``, ``ceiling_height_m``,
    ``name``, ``width`` and ``meta``. ``fmt="horizonnet"``: HorizonNet's ``img/`` +
    ``label_cor/`` layout, written by :func:`u2rle.data.horizonnet.write_horizonnet`.
    """
    width = check_width(width)
    if fmt not in ("u2rle", "horizonnet"):
        raise ValueError(f"unknown export format {fmt!r}; choose 'u2rle' or 'horizonnet'")
    if image_format not in ("png", "jpg"):
        raise ValueError(f"unknown image format {image_format!r}; choose 'png' or 'jpg'")
    samples = open_synthetic(
        n=n, seed=seed, profile=profile, split=split, val_size=n, test_size=n, furniture=furniture
    )
    out = Path(out_dir)
    if fmt == "horizonnet":
        from u2rle.data.horizonnet import write_horizonnet

        return write_horizonnet(samples, out, width)
    (out / "img").mkdir(parents=True, exist_ok=True)
    (out / "label").mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if image_format == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    count = 0
    for s in samples:
        img = s.load_image(width)
        cv2.imwrite(
            str(out / "img" / f"{s.name}.{image_format}"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params
        )
        label = {
            "name": s.name,
            "width": width,
            "polygon_m": np.asarray(s.polygon_m).tolist(),
            "camera_height_m": s.camera_height_m,
            "ceiling_height_m": s.ceiling_height_m,
            "meta": s.meta,
        }
        with open(out / "label" / f"{s.name}.json", "w", encoding="utf-8") as fh:
            json.dump(label, fh, indent=1)
        count += 1
    return count


# --------------------------------------------------------------------------------------
# Statistics (``python -m u2rle.data.synthetic --stats``)
# --------------------------------------------------------------------------------------
DEPTH_EDGES_M = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 15)


def depth_stats(profile: str = "default", n: int = 300, seed: int = 0, width: int = 256) -> dict[str, Any]:
    """Room-type mix and per-column wall-distance histogram over ``n`` generated rooms."""
    ds = open_synthetic(n=n, seed=seed, profile=profile)
    depths, types, corners = [], [], []
    for i in range(n):
        room, meta = ds.room(i)
        depths.append(geometry.raycast_depth(room.polygon, geometry.column_lons(width)))
        types.append(meta["room_type"])
        corners.append(meta["n_corners"])
    d = np.concatenate(depths)
    edges = np.array((0,) + DEPTH_EDGES_M + (np.inf,))
    hist = np.histogram(d, bins=edges)[0] / len(d)
    return {
        "profile": profile,
        "n": n,
        "frac_within_4m": float(np.mean(d <= 4.0)),
        "frac_beyond_7m": float(np.mean(d > 7.0)),
        "frac_beyond_10m": float(np.mean(d > 10.0)),
        "max_depth_m": float(d.max()),
        "hist": {f"{lo:g}-{hi:g}": float(v) for lo, hi, v in zip(edges[:-1], edges[1:], hist, strict=True)},
        "room_types": {t: types.count(t) / n for t in ROOM_TYPES},
        "corners": {str(k): corners.count(k) for k in sorted(set(corners))},
    }


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m u2rle.data.synthetic --stats [--n 300]``: print the profiles' statistics."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--stats", action="store_true")
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.stats:
        for prof in PROFILES:
            print(json.dumps(depth_stats(prof, args.n, args.seed), indent=1))


if __name__ == "__main__":
    main()
