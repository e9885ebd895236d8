"""Render a room spec as an equirectangular panorama (or as a per-pixel label map).

A :class:`Room` is everything the renderer needs: the floor polygon (metres, camera at the
origin, frame of :mod:`u2rle.geometry`), heights, doors and windows on the walls,
furniture boxes, ceiling lamps and an appearance :class:`Style`. :func:`render_room`
turns it into pixels; :meth:`Room.scaled` stretches it (the layout of
``u2rle.data.augment.pano_stretch``).

How a panorama is made (vectorised, float32, no Python loop over pixels):

1. Per column: the wall hit of the column-centre ray (depth from
   :func:`u2rle.geometry.polygon_columns`, plus which edge and where along it), and the
   integer rows where the wall starts and stops. A pixel is floor when its centre
   latitude is below the column's floor-boundary latitude and ceiling when it is above
   the ceiling-boundary latitude, exactly as the ground truth defines them: the picture's
   boundaries *are* ``sample.columns(width)`` (no anti-aliasing across them).
2. A small per-room texture atlas with the lighting baked in: the walls unrolled along the
   perimeter (paint, baseboard, doors, windows, corner and ceiling-line darkening, per-wall
   light direction), the floor and the ceiling in room coordinates (planks / carpet /
   tiles, darkening near walls and furniture, lamp pools, sun patches, lamps), with mip
   levels for distant floor and walls, and one strip per furniture box.
3. Per pixel texture coordinates (outer products of per-row and per-column terms), one
   ``cv2.remap`` into the atlas, then the camera: nadir mount shadow, sensor noise,
   blur and JPEG artefacts.

Layers: ``"rgb"`` (uint8 ``(H, W, 3)`` RGB), ``"labels"`` (uint8 ``(H, W)``: 0 ceiling,
1 wall, 2 floor; the layout only, furniture ignored, i.e. the ground truth) and
``"labels_furniture"`` (the same with 3 where furniture is in front).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import cv2
import numpy as np

from u2rle import geometry
from u2rle.data import appearance, textures
from u2rle.data.sample import check_width

__all__ = [
    "RENDER_VERSION",
    "LAYERS",
    "LABEL_CEILING",
    "LABEL_WALL",
    "LABEL_FLOOR",
    "LABEL_FURNITURE",
    "WallFeature",
    "Box",
    "Style",
    "Room",
    "RealLook",
    "random_style",
    "FURNITURE_PALETTE",
    "render_room",
    "wall_hits",
]

RENDER_VERSION = "render-1"  # bump whenever the pixels of a given room change (cache key)
LAYERS = ("rgb", "labels", "labels_furniture")
LABEL_CEILING, LABEL_WALL, LABEL_FLOOR, LABEL_FURNITURE = 0, 1, 2, 3

# Texel densities at a 1024-px-wide panorama (scaled with the width), texels per metre.
WALL_PX_PER_M = 48.0
FLOOR_PX_PER_M = 96.0
CEIL_PX_PER_M = 32.0
BOX_PX_PER_M = 48.0
MAX_WALL_STRIP_PX = 2048  # the unrolled perimeter never gets wider than this
MAX_FLOOR_TEXELS = 400_000  # cap of the floor image area (big rooms get fewer texels per m)
MAX_CEIL_TEXELS = 90_000
LIGHTMAP_PX_PER_M = 12.0
MARGIN = 2  # texels of border around each atlas region (bilinear taps never leave it)
NOISE_STD_U8 = 32.0  # std of the cached noise image (stored around 128)
MAX_DEPTH_M = 1e3  # clamp of floor / ceiling distances near the horizon (those pixels are wall)


# --------------------------------------------------------------------------------------
# Room spec
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WallFeature:
    """A door or window on edge ``edge`` (vertex ``edge`` -> ``edge + 1`` of the polygon).

    ``f0 < f1`` are fractions along the edge (so they survive scaling), ``z0 < z1`` heights
    above the floor in metres. ``kind``: ``"door"``, ``"window"``, ``"glass_door"`` or
    ``"opening"`` (a doorway into a neighbouring room; the layout still closes across it)
    or ``"picture"`` (a framed picture hanging on the wall). An opening's ``variant``: 0, a
    dimmer room behind it; 1, an open door onto a room lit like this one (its floor
    textured like a floor, brighter), as most doors of a lived-in home stand.
    """

    kind: str
    edge: int
    f0: float
    f1: float
    z0: float
    z1: float
    variant: int = 0


@dataclass(frozen=True, eq=False)
class Box:
    """A furniture box: a convex ``(4, 2)`` CCW footprint (metres) standing on the floor."""

    footprint: np.ndarray
    height: float
    kind: str
    rgb: tuple[float, float, float]
    variant: int = 0


@dataclass(frozen=True)
class Style:
    """Appearance of a room: surfaces, light and camera. Colours are RGB in [0, 1]."""

    floor_kind: str = "wood"  # wood | carpet | tile
    floor_rgb: tuple[float, float, float] = (0.6, 0.45, 0.3)
    floor_contrast: float = 1.0
    floor_scale: tuple[float, float] = (1.0, 1.0)  # pattern stretch (along, across)
    wall_rgb: tuple[float, float, float] = (0.9, 0.89, 0.86)
    wall_uneven: float = 0.015
    ceiling_rgb: tuple[float, float, float] = (0.93, 0.93, 0.92)
    baseboard_h: float = 0.09
    baseboard_rgb: tuple[float, float, float] = (0.95, 0.95, 0.93)
    crown: bool = False
    door_rgb: tuple[float, float, float] = (0.72, 0.42, 0.2)
    door_grain: float = 0.08
    frame_rgb: tuple[float, float, float] = (0.95, 0.95, 0.95)
    light_dir: float = 0.0  # world azimuth (radians) the dominant light comes from
    diffuse: float = 0.2
    ambient_ao: float = 0.3  # darkening in concave corners and along the ceiling line
    floor_ao: float = 0.25
    lamp_gain: float = 0.15
    lamp_radius: float = 0.18
    sun: bool = False
    sun_dir: float = 0.0
    sun_elev: float = 0.6
    sun_gain: float = 0.6
    window_gain: float = 1.1
    window_glow: float = 0.1
    window_haze: float = 0.4
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vertical_grad: float = 0.0
    noise: float = 2.0  # sensor noise std, 8-bit levels
    blur: float = 0.5  # Gaussian blur sigma, pixels at 1024 wide
    jpeg: int = 90  # JPEG quality, 0 = none
    nadir: bool = True
    nadir_lat_deg: float = -84.0
    fans: int = 0  # the first ``fans`` ceiling lights are fans
    fan_blades: int = 4


@dataclass(frozen=True)
class RealLook:
    """Which real textures of an appearance bank (:mod:`u2rle.data.appearance`) a room wears.

    ``bank`` is the bank file. ``walls`` has one ``(index, start)`` per polygon edge:
    bank wall ``index`` (``-1``: procedural) laid along the edge with its first texel's
    left edge at ``start`` metres along the edge (texture column
    ``(s - start) * WALL_PX_PER_M - 0.5`` at edge position ``s``, mirrored past its
    ends) and stretched vertically from the source's ceiling height to this room's.
    ``floor`` / ``ceiling``: bank plane textures (``-1``: procedural), mirror-tiled.
    ``features``: per wall feature, a bank door (doors, glass doors) or window crop
    (``-1``: procedural). ``gain`` scales the real pixels (exposure variation).
    """

    bank: str
    walls: tuple[tuple[int, float], ...] = ()
    floor: int = -1
    ceiling: int = -1
    features: tuple[int, ...] = ()
    gain: float = 1.0


@dataclass(frozen=True, eq=False)
class Room:
    """A renderable room. ``polygon`` is CCW, cleaned, camera at the origin (metres).

    ``tex_frame`` (2x2) maps world floor coordinates to floor-texture coordinates (the
    planks' frame); ``seed`` drives the per-render choices (texture offsets, noise).
    """

    polygon: np.ndarray
    camera_height: float
    ceiling_height: float
    features: tuple[WallFeature, ...] = ()
    boxes: tuple[Box, ...] = ()
    lights: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    style: Style = field(default_factory=Style)
    tex_frame: np.ndarray = field(default_factory=lambda: np.eye(2))
    seed: int = 0
    real: RealLook | None = None

    def scaled(self, kx: float, kz: float) -> Room:
        """The room stretched by ``kz`` along world x and ``kx`` along world y.

        This is the layout of ``pano_stretch(image, kx, kz)``: polygon ``(x, y) -> (kz x,
        kx y)``, furniture and lamps moved with it, heights and camera unchanged; textures
        stretch with the room (the texture frame is scaled inversely).
        """
        s = np.array([kz, kx], dtype=np.float64)
        if np.any(s <= 0):
            raise ValueError(f"scale factors must be positive, got kx={kx}, kz={kz}")
        return replace(
            self,
            polygon=self.polygon * s,
            boxes=tuple(replace(b, footprint=b.footprint * s) for b in self.boxes),
            lights=self.lights * s,
            tex_frame=self.tex_frame @ np.diag(1.0 / s),
        )


# --------------------------------------------------------------------------------------
# Appearance sampling
# --------------------------------------------------------------------------------------
# Palettes (RGB, 0..1) picked to resemble furnished homes (white walls, wood / carpet).
_WALL_PALETTE = np.array(
    [
        [0.93, 0.92, 0.89],
        [0.90, 0.89, 0.85],
        [0.95, 0.94, 0.92],
        [0.88, 0.86, 0.80],
        [0.86, 0.87, 0.87],
        [0.82, 0.80, 0.74],
        [0.80, 0.84, 0.83],
        [0.84, 0.82, 0.86],
        [0.78, 0.75, 0.68],
        [0.70, 0.74, 0.76],
    ]
)
_WALL_P = np.array([0.24, 0.2, 0.16, 0.12, 0.1, 0.07, 0.03, 0.02, 0.04, 0.02])
_FLOOR_PALETTES = {
    "wood": np.array(
        [
            [0.72, 0.55, 0.38],
            [0.58, 0.40, 0.24],
            [0.42, 0.29, 0.19],
            [0.30, 0.21, 0.15],
            [0.60, 0.56, 0.50],
            [0.78, 0.66, 0.50],
        ]
    ),
    "carpet": np.array(
        [
            [0.62, 0.57, 0.50],
            [0.52, 0.50, 0.48],
            [0.55, 0.50, 0.43],
            [0.45, 0.44, 0.45],
            [0.66, 0.62, 0.54],
            [0.40, 0.37, 0.33],
        ]
    ),
    "tile": np.array(
        [
            [0.80, 0.78, 0.74],
            [0.62, 0.60, 0.58],
            [0.70, 0.62, 0.52],
            [0.55, 0.38, 0.28],
            [0.85, 0.85, 0.84],
            [0.45, 0.45, 0.46],
        ]
    ),
}
_DOOR_PALETTE = np.array(
    [[0.74, 0.44, 0.20], [0.93, 0.93, 0.91], [0.55, 0.34, 0.19], [0.35, 0.24, 0.16], [0.80, 0.62, 0.42]]
)
FURNITURE_PALETTE = np.array(
    [
        [0.35, 0.33, 0.32],
        [0.55, 0.52, 0.48],
        [0.72, 0.45, 0.22],
        [0.30, 0.20, 0.14],
        [0.85, 0.84, 0.80],
        [0.25, 0.30, 0.40],
        [0.60, 0.50, 0.38],
        [0.45, 0.28, 0.25],
    ]
)


def _jitter(
    rng: np.random.Generator, rgb: np.ndarray, bright: float, tint: float = 0.015
) -> tuple[float, float, float]:
    """A palette colour with its brightness varied by ``bright`` and its hue barely (``tint``)."""
    c = np.clip(rgb * (1.0 + rng.normal(0.0, tint, 3)) * rng.uniform(1 - bright, 1 + bright), 0.02, 1.0)
    return tuple(float(v) for v in c)


def random_style(rng: np.random.Generator) -> Style:
    """Draw an appearance: surfaces, lighting and camera degradation, from ``rng``."""
    floor_kind = str(rng.choice(["wood", "carpet", "tile"], p=[0.45, 0.35, 0.2]))
    pal = _FLOOR_PALETTES[floor_kind]
    floor_rgb = _jitter(rng, pal[rng.integers(len(pal))], 0.12)
    wall_rgb = _jitter(rng, _WALL_PALETTE[rng.choice(len(_WALL_PALETTE), p=_WALL_P)], 0.03, 0.008)
    ceiling = np.clip(np.array([0.94, 0.94, 0.93]) * rng.uniform(0.8, 0.98), 0, 1)  # lit indirectly
    if rng.random() < 0.7:
        base = np.clip(np.array(wall_rgb) * 1.03 + 0.03, 0, 1)
    else:
        base = _DOOR_PALETTE[rng.integers(len(_DOOR_PALETTE))]
    lum = np.array([0.3, 0.59, 0.11])
    floor_lum = 1.1 * float(np.asarray(floor_rgb) @ lum)  # as lit: floors get the lamps' pools
    if abs(0.8 * float(base @ lum) - floor_lum) < 0.2:
        # a baseboard as bright as the floor hides the floor line: real ones rarely match
        base = (
            np.clip(np.asarray(floor_rgb) * 0.5, 0, 1) if floor_lum > 0.55 else np.array([0.96, 0.96, 0.94])
        )
    door = _DOOR_PALETTE[rng.choice(len(_DOOR_PALETTE), p=[0.35, 0.3, 0.15, 0.1, 0.1])]
    wood_door = bool(door[0] - door[2] > 0.2)
    frame = np.array([0.95, 0.95, 0.94]) if rng.random() < 0.75 else door
    along = float(rng.uniform(0.8, 1.5))
    across = float(rng.uniform(0.9, 1.5) if floor_kind == "wood" else along)
    if floor_kind == "tile":
        across = along = float(rng.uniform(0.6, 1.3))
    return Style(
        floor_kind=floor_kind,
        floor_rgb=floor_rgb,
        floor_contrast=float(rng.uniform(0.5, 1.1)),
        floor_scale=(along, across),
        wall_rgb=wall_rgb,
        wall_uneven=float(rng.uniform(0.005, 0.03)),
        ceiling_rgb=tuple(float(v) for v in ceiling),
        baseboard_h=float(rng.uniform(0.06, 0.15)),
        baseboard_rgb=tuple(float(v) for v in base),
        crown=bool(rng.random() < 0.2),
        door_rgb=_jitter(rng, door, 0.08, 0.01),
        door_grain=float(rng.uniform(0.05, 0.12) if wood_door else 0.01),
        frame_rgb=tuple(float(v) for v in frame),
        light_dir=float(rng.uniform(-np.pi, np.pi)),
        diffuse=float(rng.uniform(0.08, 0.3)),
        ambient_ao=float(rng.uniform(0.15, 0.4)),
        floor_ao=float(rng.uniform(0.1, 0.35)),
        lamp_gain=float(rng.uniform(0.0, 0.3)),
        lamp_radius=float(rng.uniform(0.1, 0.25)),
        sun=bool(rng.random() < 0.3),
        sun_dir=float(rng.uniform(-0.9, 0.9)),
        sun_elev=float(rng.uniform(0.35, 0.9)),
        sun_gain=float(rng.uniform(0.2, 0.5)),
        window_gain=float(rng.uniform(1.1, 1.5)),
        window_glow=float(rng.uniform(0.0, 0.2)),
        window_haze=float(rng.uniform(0.2, 0.85)),
        exposure=float(rng.uniform(0.88, 1.08)),
        white_balance=tuple(float(v) for v in 1.0 + rng.normal(0.0, 0.015, 3)),
        vertical_grad=float(rng.uniform(-0.12, 0.12)),
        noise=float(rng.uniform(0.8, 4.0)),
        blur=float(rng.uniform(0.3, 0.9)),
        jpeg=int(rng.integers(65, 93)) if rng.random() < 0.75 else 0,
        nadir=bool(rng.random() < 0.7),
        nadir_lat_deg=float(rng.uniform(-85.0, -80.0)),
    )


# --------------------------------------------------------------------------------------
# Per-width grids and the cached noise
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    lat: np.ndarray  # (H,) float64 row-centre latitudes, decreasing
    neg_lat: np.ndarray  # (H,) increasing, for searchsorted
    tan: np.ndarray  # (H,) float32
    dirs: np.ndarray  # (W, 2) float64 column directions
    rows: np.ndarray  # (H, 1) int32


@lru_cache(maxsize=8)
def _grid(width: int) -> _Grid:
    h = width // 2
    lat = geometry.row_to_lat(np.arange(h), h)
    return _Grid(
        lat=lat,
        neg_lat=-lat,
        tan=np.tan(lat).astype(np.float32),
        dirs=geometry.lon_to_dir(geometry.column_lons(width)),
        rows=np.arange(h, dtype=np.int32)[:, None],
    )


@lru_cache(maxsize=4)
def _noise_image(width: int) -> np.ndarray:
    """A fixed Gaussian noise image, uint8 around 128, a bit larger than the panorama."""
    rng = np.random.default_rng([977, width])
    h = width // 2
    n = rng.standard_normal((h + 32, width + 32, 3), dtype=np.float32) * NOISE_STD_U8 + 128.0
    out = np.clip(n, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _rows_below(grid: _Grid, lat: np.ndarray) -> np.ndarray:
    """First row whose centre latitude is strictly below ``lat`` (per column)."""
    return np.searchsorted(grid.neg_lat, -np.asarray(lat), side="right").astype(np.int32)


def _rows_above(grid: _Grid, lat: np.ndarray) -> np.ndarray:
    """Number of rows whose centre latitude is strictly above ``lat`` (per column)."""
    return np.searchsorted(grid.neg_lat, -np.asarray(lat), side="left").astype(np.int32)


# --------------------------------------------------------------------------------------
# Ray casting with the hit edge
# --------------------------------------------------------------------------------------
def wall_hits(polygon: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest edge hit of rays from the origin: ``(t, edge, u)``, each ``(K,)``.

    ``t`` is the distance (``inf`` without a hit, as :func:`u2rle.geometry.raycast_depth`,
    which uses the same formula), ``edge`` the index of the hit edge (vertex ``edge`` to
    ``edge + 1``; -1 without a hit) and ``u`` in [0, 1] the position along it.
    """
    a = np.asarray(polygon, dtype=np.float64)
    e = np.roll(a, -1, axis=0) - a  # (E, 2)
    r = dirs[:, None, :]  # (K, 1, 2)
    denom = r[..., 0] * e[None, :, 1] - r[..., 1] * e[None, :, 0]  # (K, E)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / denom
        u = (a[None, :, 0] * r[..., 1] - a[None, :, 1] * r[..., 0]) / denom
    ok = (np.abs(denom) > 1e-15) & (u >= -1e-12) & (u <= 1 + 1e-12) & (t > 1e-12)
    t = np.where(ok, t, np.inf)
    edge = np.argmin(t, axis=1)
    k = np.arange(len(dirs))
    tt = t[k, edge]
    uu = np.clip(np.where(np.isfinite(tt), u[k, edge], 0.0), 0.0, 1.0)
    return tt, np.where(np.isfinite(tt), edge, -1), uu


def _box_hits(fp: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Entry and exit distance of rays through a convex footprint, the entry edge and ``u``."""
    a = fp
    e = np.roll(a, -1, axis=0) - a
    r = dirs[:, None, :]
    denom = r[..., 0] * e[None, :, 1] - r[..., 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / denom
        u = (a[None, :, 0] * r[..., 1] - a[None, :, 1] * r[..., 0]) / denom
    ok = (np.abs(denom) > 1e-15) & (u >= 0) & (u <= 1) & (t > 1e-9)
    t_in = np.where(ok, t, np.inf)
    t_out = np.where(ok, t, -np.inf).max(axis=1)
    edge = np.argmin(t_in, axis=1)
    k = np.arange(len(dirs))
    tin = t_in[k, edge]
    return tin, t_out, edge, np.clip(np.nan_to_num(u[k, edge]), 0.0, 1.0)


# --------------------------------------------------------------------------------------
# Atlas construction
# --------------------------------------------------------------------------------------
def _to_u8(rgb: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] -> uint8 (rounded, saturated)."""
    return cv2.convertScaleAbs(np.ascontiguousarray(rgb, dtype=np.float32), alpha=255.0)


@lru_cache(maxsize=96)
def _resized(name: str, w: int, h: int) -> np.ndarray:
    """Pattern ``name`` resized to ``(h, w)`` (cached; callers quantise the sizes)."""
    out = cv2.resize(textures.pattern(name), (w, h), interpolation=cv2.INTER_AREA)
    out.setflags(write=False)
    return out


def _bgr(rgb, style: Style) -> np.ndarray:
    """RGB colour -> BGR float32 with exposure and white balance applied."""
    c = np.asarray(rgb, np.float32) * np.asarray(style.white_balance, np.float32) * style.exposure
    return c[::-1].copy()


def _pad(img: np.ndarray, wrap_x: bool = False) -> np.ndarray:
    m = MARGIN
    if wrap_x:
        img = cv2.copyMakeBorder(img, 0, 0, m, m, cv2.BORDER_WRAP)
        return cv2.copyMakeBorder(img, m, m, 0, 0, cv2.BORDER_REPLICATE)
    return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_REPLICATE)


def _colour_u8(grey: np.ndarray, bgr: np.ndarray) -> np.ndarray:
    """``(h, w)`` brightness times a BGR colour in [0, 1] -> ``(h, w, 4)`` uint8 (saturated).

    Atlas texels have 4 channels (the 4th unused): OpenCV's remap is much faster on 4.
    """
    g = np.ascontiguousarray(grey, dtype=np.float32)
    if g.size == 0:
        return np.zeros(g.shape + (4,), np.uint8)
    b, gg, r = (cv2.convertScaleAbs(g, alpha=255.0 * float(c)) for c in bgr)
    return cv2.merge([b, gg, r, b])


class _Atlas:
    """Shelf-packs padded uint8 regions into one image; remembers each region's origin."""

    def __init__(self) -> None:
        self.items: list[np.ndarray] = []

    def add(self, img: np.ndarray) -> int:
        self.items.append(img)
        return len(self.items) - 1

    def pack(self) -> tuple[np.ndarray, list[tuple[int, int]]]:
        width = max(1024, max(i.shape[1] for i in self.items))
        order = sorted(range(len(self.items)), key=lambda k: -self.items[k].shape[0])
        origins: list[tuple[int, int]] = [(0, 0)] * len(self.items)
        x = y = shelf_h = 0
        for k in order:
            h, w = self.items[k].shape[:2]
            if x + w > width:
                y += shelf_h
                x = shelf_h = 0
            origins[k] = (x + MARGIN, y + MARGIN)  # origin of the region's core
            x += w
            shelf_h = max(shelf_h, h)
        # 4 channels: OpenCV's remap has a much faster path for them (measured 2.6x)
        atlas = np.zeros((y + shelf_h, width, 4), np.uint8)
        for k, img in enumerate(self.items):
            ox, oy = origins[k][0] - MARGIN, origins[k][1] - MARGIN
            atlas[oy : oy + img.shape[0], ox : ox + img.shape[1]] = img
        return atlas, origins


def _perimeter(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    e = np.roll(poly, -1, axis=0) - poly
    lengths = np.linalg.norm(e, axis=1)
    offsets = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    return lengths, offsets, float(lengths.sum())


def _mirror(tc: np.ndarray, n: int) -> np.ndarray:
    """Continuous texel coordinates folded into ``[-0.5, n - 0.5]`` by mirror repetition."""
    m = np.mod(tc + 0.5, 2 * n)
    return np.where(m < n, m, 2 * n - m) - 0.5


def _flat_field(img: np.ndarray) -> np.ndarray:
    """A plane texture with its slow light gradient divided out (so mirror tiling shows no pattern)."""
    f = img.astype(np.float32)
    low = cv2.GaussianBlur(f, (0, 0), max(2.0, img.shape[0] / 6.0))
    out = f / np.maximum(low, 1.0) * f.reshape(-1, f.shape[2]).mean(axis=0)
    return np.clip(out, 0, 255).astype(np.uint8)


def _wall_level(k: float) -> int:
    """The power-of-two reduction of bank walls that is not coarser than ``k`` texels per metre."""
    level = 0
    while appearance.WALL_PX_PER_M / 2.0 ** (level + 1) >= k * 1.2 and level < 3:
        level += 1
    return level


@lru_cache(maxsize=8)
def _real_textures(path: str, level: int = 0) -> dict[str, list]:
    """A bank's textures as BGRA uint8 (OpenCV's fast remap path); walls at mip ``level``.

    Planes, doors and windows stay at full size (they are resized per room).
    """
    bank = appearance.load_bank(path)

    def prep(img: np.ndarray, lv: int) -> np.ndarray:
        out = cv2.cvtColor(img, cv2.COLOR_RGB2BGRA)
        for _ in range(lv):
            if min(out.shape[:2]) >= 4:
                out = cv2.resize(out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_AREA)
        return out

    return {
        "walls": [prep(w, level) for w in bank.walls],
        "wall_len": [w.shape[1] / appearance.WALL_PX_PER_M for w in bank.walls],
        "doors": [prep(d, 0) for d in bank.doors],
        "windows": [prep(d, 0) for d in bank.windows],
        "floors": [_flat_field(prep(f, 0)) for f in bank.floors],
        "ceilings": [_flat_field(prep(c, 0)) for c in bank.ceilings],
    }


def _shade_u8(img: np.ndarray, shade: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """``img * shade * gain`` for a BGRA uint8 image, ``(h, w)`` shade and a BGR gain (saturated).

    Done in 8 bits (shade stored as 1/128 steps, up to 2x) for speed.
    """
    sh = np.clip(np.asarray(shade, np.float32) * 128.0, 0, 255)
    g = np.append(np.asarray(gain, np.float32)[:3], 1.0)
    planes = [cv2.convertScaleAbs(sh, alpha=float(c)) for c in g]
    return cv2.multiply(img, cv2.merge(planes), scale=1.0 / 128.0)


def _plane_tile(tex: np.ndarray, src_k: float, k: float) -> np.ndarray:
    """A bank plane texture at ``k`` texels per metre, mirror-extended to a periodic tile (BGRA)."""
    n = max(4, int(round(tex.shape[0] * k / src_k)))
    t = cv2.resize(tex, (n, n), interpolation=cv2.INTER_AREA if n < tex.shape[0] else cv2.INTER_LINEAR)
    top = np.concatenate([t, t[:, ::-1]], axis=1)
    return np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))


def _wall_strip(room: Room, scale: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The walls unrolled along the perimeter: ``(Hs, Ws, 4)`` BGR. uint8 core, texels per metre.

    Column ``j`` is perimeter position ``(j + 0.5) / k`` metres, row ``i`` height
    ``hc - (i + 0.5) / k`` (row 0 at the ceiling).
    """
    st = room.style
    poly = room.polygon
    hc = room.ceiling_height
    lengths, offsets, total = _perimeter(poly)
    k = min(WALL_PX_PER_M * scale, MAX_WALL_STRIP_PX / total)
    ws = int(np.ceil(total * k / 2.0)) * 2
    k = ws / total  # exact, so the strip wraps seamlessly around the room
    hs = int(np.ceil(hc * k / 2.0)) * 2
    pos = (np.arange(ws) + 0.5) / k  # perimeter position of each strip column
    z = hc - (np.arange(hs) + 0.5) / k  # height of each strip row
    edge = np.clip(np.searchsorted(offsets, pos, side="right") - 1, 0, len(poly) - 1)
    s = pos - offsets[edge]

    # per-column light: Lambert on the wall's inward normal, darkening in concave corners
    e = np.roll(poly, -1, axis=0) - poly
    normal = np.stack([-e[:, 1], e[:, 0]], 1) / lengths[:, None]  # CCW: interior on the left
    light = np.array([np.cos(st.light_dir), np.sin(st.light_dir)])
    lam = (1.0 - st.diffuse) + st.diffuse * 1.4 * np.clip(normal @ light, 0, 1)
    prev_e = np.roll(e, 1, axis=0)
    concave = (prev_e[:, 0] * e[:, 1] - prev_e[:, 1] * e[:, 0]) > 0  # inside corner at vertex i
    d_start = np.where(concave[edge], s, np.inf)
    d_end = np.where(np.roll(concave, -1)[edge], lengths[edge] - s, np.inf)
    corner = 1.0 - st.ambient_ao * 0.8 * np.exp(-np.minimum(d_start, d_end) / 0.18)
    col_f = lam[edge] * corner
    if len(room.lights):
        wall_pt = poly[edge] + (s / lengths[edge])[:, None] * e[edge]
        dl = np.min(np.linalg.norm(wall_pt[:, None, :] - room.lights[None], axis=2), axis=1)
        col_f = col_f * (1.0 + st.lamp_gain * np.exp(-(dl**2) / (2 * 1.5**2)))
    windows = [f for f in room.features if f.kind in ("window", "glass_door")]
    if windows:  # daylight: walls are brighter near windows (distance along the perimeter)
        centres = np.array([offsets[f.edge] + 0.5 * (f.f0 + f.f1) * lengths[f.edge] for f in windows])
        dw = np.abs(pos[:, None] - centres[None, :])
        dw = np.minimum(dw, total - dw).min(axis=1)
        col_f = col_f * (1.0 + st.window_glow * np.exp(-dw / 1.2))
    col_f = np.minimum(col_f, 1.12)  # keep white walls from burning out entirely
    row_f = (1.0 - st.ambient_ao * np.exp(-(hc - z) / 0.14) - 0.25 * st.ambient_ao * np.exp(-z / 0.12)) * (
        1.0 + st.vertical_grad * (z / hc - 0.5)
    )
    tsz = max(8, int(round(textures.pattern("plaster").shape[0] * k / textures.PATTERN_PX_PER_M / 4)) * 4)
    plaster_off = tuple((rng.random(2) * tsz).astype(int))
    all_real = room.real is not None and len(room.real.walls) == len(poly) and min(i for i, _ in room.real.walls) >= 0
    if all_real:  # every wall is covered by real texture below: skip the paint
        img = np.zeros((hs, ws, 4), np.uint8)
    else:
        shade = (row_f[:, None] * col_f[None, :]).astype(np.float32)  # (Hs, Ws)
        pl = 1.0 + st.wall_uneven * _resized("plaster", tsz, tsz)
        grey = shade * textures.tile_to(pl, (hs, ws), plaster_off)
        img = _colour_u8(grey, _bgr(st.wall_rgb, st))

    # baseboard (and a crown moulding): rows near the floor / ceiling
    bb_rows = z < st.baseboard_h
    if bb_rows.any() and not all_real:
        bb_shade = np.where(z[bb_rows] > st.baseboard_h - 1.5 / k, 1.12, 1.0)[:, None] * col_f[None, :] * 0.97
        img[bb_rows] = _colour_u8(bb_shade, _bgr(st.baseboard_rgb, st))
        top = np.flatnonzero(bb_rows)[0]
        if top > 0:
            img[top - 1] = (img[top - 1] * 0.75).astype(np.uint8)  # the shadow line over the baseboard
    cr = (hc - z) < 0.07
    if st.crown and cr.any() and not all_real:
        img[cr] = _colour_u8(0.92 * np.ones((int(cr.sum()), 1)) * col_f[None, :], _bgr(st.ceiling_rgb, st))
        img[0] = (img[0] * 0.8).astype(np.uint8)  # the shadow of the crown's top against the ceiling
        last = np.flatnonzero(cr)[-1]
        if last + 1 < hs:
            img[last + 1] = (img[last + 1] * 0.8).astype(np.uint8)

    real = room.real
    bank = _real_textures(real.bank, _wall_level(k)) if real is not None else None
    if bank is not None and real.walls:  # real walls replace paint, baseboard and crown
        gain = _bgr((real.gain,) * 3, st)
        for ei, (idx, start) in enumerate(real.walls):
            cols = np.flatnonzero(edge == ei) if idx >= 0 else ()
            if not len(cols):
                continue
            tex = bank["walls"][idx]
            ht, lt = tex.shape[:2]
            kt = lt / bank["wall_len"][idx]  # texels per metre at this mip level
            tc = _mirror((s[cols] - start) * kt - 0.5, lt)
            tr = (1.0 - z / hc) * ht - 0.5
            patch = cv2.remap(tex, np.broadcast_to(tc[None, :], (hs, len(cols))).astype(np.float32),
                              np.broadcast_to(tr[:, None], (hs, len(cols))).astype(np.float32),
                              cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            # per-column shade (corner darkening) and per-channel gain, in 1/128 steps
            sh = np.clip(corner[cols][:, None] * np.append(gain, 1.0)[None, :] * 128.0, 0, 511).astype(np.uint16)
            img[:, cols] = np.minimum((patch.astype(np.uint16) * sh[None]) >> 7, 255).astype(np.uint8)

    # doors and windows, pasted into their rectangles of the strip
    for fi, f in enumerate(room.features):
        x0 = (offsets[f.edge] + f.f0 * lengths[f.edge]) * k
        x1 = (offsets[f.edge] + f.f1 * lengths[f.edge]) * k
        c0, c1 = int(round(x0)), int(round(x1))
        r0 = int(round((hc - f.z1) * k))
        r1 = int(round((hc - f.z0) * k))
        vals = rng.random(6)  # drawn before any skip: the same draws at every width
        if c1 - c0 < 3 or r1 - r0 < 3:
            continue
        fw, fh = c1 - c0, r1 - r0
        cols = np.arange(c0, c1) % ws
        crop = real.features[fi] if bank is not None and fi < len(real.features) else -1
        if f.kind == "picture":
            img[r0:r1, cols] = _picture(fh, fw, k, vals, st)
        elif crop >= 0 and f.kind != "opening":
            src = bank["doors" if f.kind in ("door", "glass_door") else "windows"][crop]
            pasted = cv2.resize(src, (fw, fh), interpolation=cv2.INTER_AREA)
            gain = np.append(_bgr((real.gain,) * 3, st), 1.0).astype(np.float32)
            img[r0:r1, cols] = cv2.convertScaleAbs(pasted.astype(np.float32) * gain)
        elif f.kind == "opening":
            img[r0:r1, cols] = _opening(room, f, fh, fw, k, col_f[cols], vals)
        elif f.kind == "door":
            shade_d = textures.door_image(fh, fw, f.variant, vals)
            gy = int(vals[1] * fh)
            gr = np.roll(_resized("grain", max(4, fw // 4 * 4), max(4, fh // 4 * 4)), gy, axis=0)
            gr = cv2.resize(gr, (fw, fh), interpolation=cv2.INTER_NEAREST)
            g = shade_d * (1.0 + st.door_grain * gr) * col_f[cols][None, :].astype(np.float32)
            img[r0:r1, cols] = _colour_u8(g, _bgr(st.door_rgb, st))
        else:
            frame_px = max(1, int(round(0.05 * k)))
            mull = (int(f.variant % 3), int(f.variant // 3 % 2)) if f.kind == "window" else (1, 0)
            win, frame_mask = textures.window_image(
                fh,
                fw,
                frame_px,
                mull,
                (int(vals[4] * 1000), int(vals[5] * 1000)),
                np.asarray(st.frame_rgb, np.float32),
                st.window_gain,
                st.window_haze,
            )
            win = win[..., ::-1] * np.asarray(st.white_balance[::-1], np.float32)
            # the frame takes the room's light; the view out stays bright
            lit = win * np.where(frame_mask[..., None], col_f[cols][None, :, None] * st.exposure, 1.0)
            img[r0:r1, cols, :3] = _to_u8(lit)
            sill = max(1, int(0.03 * k))
            if f.kind == "window" and r1 + sill < hs:
                img[r1 : r1 + sill, cols] = _colour_u8(
                    np.full((sill, 1), 1.05) * col_f[cols][None, :], _bgr(st.frame_rgb, st)
                )
    return img, k


def _picture(fh: int, fw: int, k: float, vals: np.ndarray, st: Style) -> np.ndarray:
    """A framed picture: a frame, a mat and a blurred colourful image, ``(fh, fw, 4)`` BGRA uint8."""
    rng = np.random.default_rng((vals * 1e6).astype(np.int64))
    base = rng.uniform(0.15, 0.85, 3)
    n = [textures.fft_noise(rng, (32, 32), beta=2.0) for _ in range(3)]
    art = np.stack([np.clip(base[c] + 0.18 * n[c], 0, 1) for c in range(3)], -1).astype(np.float32)
    art = cv2.resize(art, (fw, fh), interpolation=cv2.INTER_LINEAR)
    frame = max(1, int(round(0.03 * k)))
    fr = np.array([0.1, 0.08, 0.06]) if vals[3] < 0.6 else np.array([0.8, 0.7, 0.45])
    art[:frame] = art[-frame:] = art[:, :frame] = art[:, -frame:] = fr
    bgr = art[..., ::-1] * np.asarray(st.white_balance[::-1], np.float32) * st.exposure
    out = _to_u8(bgr)
    return cv2.cvtColor(out, cv2.COLOR_BGR2BGRA)


def _opening(
    room: Room, f: WallFeature, fh: int, fw: int, k: float, col_f: np.ndarray, vals: np.ndarray
) -> np.ndarray:
    """A doorway into a neighbouring room: its floor, its far wall and a casing, ``(fh, fw, 4)`` uint8.

    The far room's floor line is drawn where a wall ``depth`` metres behind the opening
    would appear from the camera: ``z = h_cam * depth / (d + depth)`` on the opening's plane,
    ``d`` the camera's distance to it. Variant 0 is a dimmer room; variant 1 (an open door)
    a room about as bright as this one, whose floor carries a texture that recedes (its
    grain finer towards the far wall) and whose far wall meets it at a baseboard.
    """
    st = room.style
    poly = room.polygon
    a, b = poly[f.edge], poly[(f.edge + 1) % len(poly)]
    d = float(np.linalg.norm(a + 0.5 * (f.f0 + f.f1) * (b - a)))
    depth = 1.5 + 3.0 * float(vals[2])
    z_line = room.camera_height * depth / (d + depth)
    z = f.z1 - (np.arange(fh) + 0.5) / k  # heights of the rows
    lit = f.variant == 1
    dim = (0.75 + 0.4 * float(vals[3])) if lit else (0.45 + 0.35 * float(vals[3]))
    far_floor = (z < z_line)[:, None]
    # far floor darkens with distance (towards the line), the far wall is lit from the side
    floor_grey = dim * (0.75 + 0.25 * np.clip(1.0 - z / max(z_line, 1e-3), 0, 1))
    wall_grey = dim * (0.9 + 0.2 * np.linspace(0.0, 1.0, fw))[None, :] * np.ones((fh, 1))
    floor_g = np.broadcast_to(floor_grey[:, None], (fh, fw)).astype(np.float32)
    if lit:
        # a receding texture: horizontal bands (planks, carpet rows) whose spacing shrinks
        # with the ground distance behind the opening, and a baseboard under the far wall
        # a row at height z of the opening plane sees the floor d h / (h - z) from the camera
        ground = d * room.camera_height / np.maximum(room.camera_height - z, 1e-3) - d
        phase = 2 * np.pi * (ground / (0.12 + 0.1 * float(vals[4])) + float(vals[5]))
        floor_g = floor_g * (1.0 + 0.06 * np.sin(phase)[:, None]).astype(np.float32)
        base = (z >= z_line) & (z < z_line + 0.08 * d / (d + depth))  # 8 cm at the far wall
        wall_grey = np.where(base[:, None], wall_grey * 1.12, wall_grey)
    img = np.where(
        far_floor[..., None],
        _colour_u8(floor_g, _bgr(st.floor_rgb, st)),
        _colour_u8(wall_grey, _bgr(st.wall_rgb, st)),
    )
    line = int(np.clip(np.searchsorted(-z, -z_line), 0, fh - 1))
    img[max(0, line - 1) : line + 1] = (img[max(0, line - 1) : line + 1] * 0.7).astype(np.uint8)
    casing = max(1, int(round(0.06 * k)))
    frame = _colour_u8(np.ones((1, 1)) * 1.03, _bgr(st.frame_rgb, st))[0, 0]
    img[:casing] = frame
    img[:, :casing] = frame
    img[:, fw - casing :] = frame
    img[: casing + 1, casing : fw - casing] = (img[: casing + 1, casing : fw - casing] * 0.85).astype(
        np.uint8
    )
    shade = np.clip(col_f, 0.5, 1.5).astype(np.float32)[None, :, None]
    frame_mask = np.zeros((fh, fw, 1), bool)
    frame_mask[:casing] = frame_mask[:, :casing] = frame_mask[:, fw - casing :] = True
    return np.where(frame_mask, (img * shade).clip(0, 255).astype(np.uint8), img)


def _lightmap(
    room: Room, qpoly: np.ndarray, qmin: np.ndarray, size: tuple[int, int], k: float, for_floor: bool
) -> np.ndarray:
    """Low-resolution brightness over the floor (or ceiling) image, resized to ``size`` (w, h).

    The low-resolution grid spans exactly the extent of the target image, so that the
    resize lines the two up.
    """
    st = room.style
    wl = max(4, int(round(size[0] * LIGHTMAP_PX_PER_M / k)))
    hl = max(4, int(round(size[1] * LIGHTMAP_PX_PER_M / k)))
    kl = np.array([wl * k / size[0], hl * k / size[1]])  # lightmap texels per metre (x, y)

    def px(q: np.ndarray) -> np.ndarray:  # texture coordinates -> fixed-point lightmap pixels
        return np.round(((q - qmin) * kl - 0.5) * 8).astype(np.int32)

    mask = np.zeros((hl, wl), np.uint8)
    cv2.fillPoly(mask, [px(qpoly)], 255, lineType=cv2.LINE_8, shift=3)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3) / float(kl.mean())  # distance to the wall
    ao = st.floor_ao if for_floor else st.ambient_ao * 0.6
    light = 1.0 - ao * np.exp(-dist / (0.22 if for_floor else 0.3))
    if len(room.lights):
        yy, xx = np.mgrid[0:hl, 0:wl].astype(np.float32)
        qx = (xx + 0.5) / kl[0] + qmin[0]
        qy = (yy + 0.5) / kl[1] + qmin[1]
        sigma = 1.8 if for_floor else 1.1
        gain = st.lamp_gain * (0.6 if for_floor else 1.5)
        for p in room.lights @ room.tex_frame.T:
            light = light + gain * np.exp(-((qx - p[0]) ** 2 + (qy - p[1]) ** 2) / (2 * sigma**2))
    if for_floor:
        if room.boxes:
            shadow = np.zeros((hl, wl), np.float32)
            for b in room.boxes:
                cv2.fillPoly(shadow, [px(b.footprint @ room.tex_frame.T)], 1.0, lineType=cv2.LINE_AA, shift=3)
            shadow = cv2.GaussianBlur(shadow, (0, 0), 0.12 * float(kl.mean()) + 0.5)
            light = light * (1.0 - 0.45 * shadow)
        if st.sun:
            sun = np.zeros((hl, wl), np.float32)
            poly = room.polygon
            lengths, _, _ = _perimeter(poly)
            for f in room.features:
                if f.kind not in ("window", "glass_door"):
                    continue
                a, b = poly[f.edge], poly[(f.edge + 1) % len(poly)]
                e = (b - a) / lengths[f.edge]
                n = np.array([-e[1], e[0]])
                d = np.cos(st.sun_dir) * n + np.sin(st.sun_dir) * e  # into the room
                p0, p1 = a + f.f0 * (b - a), a + f.f1 * (b - a)
                reach = 1.0 / np.tan(st.sun_elev)
                quad = np.array(
                    [
                        p0 + d * f.z0 * reach,
                        p1 + d * f.z0 * reach,
                        p1 + d * f.z1 * reach,
                        p0 + d * f.z1 * reach,
                    ]
                )
                cv2.fillPoly(sun, [px(quad @ room.tex_frame.T)], 1.0, lineType=cv2.LINE_AA, shift=3)
            sun = cv2.GaussianBlur(sun, (0, 0), 0.6) * (mask > 0)
            light = light + st.sun_gain * sun
    return cv2.resize(light.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)


def _surface(
    room: Room, scale: float, rng: np.random.Generator, floor: bool
) -> tuple[list[np.ndarray], float, np.ndarray]:
    """Floor (with mip levels) or ceiling image in texture coordinates.

    Returns the BGR uint8 core images (level 0 first), texels per metre at level 0, and
    ``qmin`` (texture-frame coordinates of texel (0, 0)'s corner).
    """
    st = room.style
    qpoly = room.polygon @ room.tex_frame.T
    qmin = qpoly.min(axis=0) - 0.05
    ext = qpoly.max(axis=0) + 0.05 - qmin
    if floor:
        k = min(FLOOR_PX_PER_M * scale, np.sqrt(MAX_FLOOR_TEXELS / (ext[0] * ext[1])))
    else:
        k = min(CEIL_PX_PER_M * scale, np.sqrt(MAX_CEIL_TEXELS / (ext[0] * ext[1])))
    quant = 4 if floor else 1
    w = int(np.ceil(ext[0] * k / quant)) * quant
    h = int(np.ceil(ext[1] * k / quant)) * quant
    light = _lightmap(room, qpoly, qmin, (w, h), k, for_floor=floor)
    real = room.real
    idx = -1 if real is None else (real.floor if floor else real.ceiling)
    if idx >= 0:
        src = _real_textures(real.bank)["floors" if floor else "ceilings"][idx]
        tile = _plane_tile(src, appearance.FLOOR_PX_PER_M if floor else appearance.CEIL_PX_PER_M, k)
        off = (int(rng.random() * tile.shape[0]), int(rng.random() * tile.shape[1]))
        gain = np.append(_bgr((real.gain,) * 3, st), 1.0).astype(np.float32)
        # the real texture carries its own light; keep the room's darkening near walls and furniture
        img = _shade_u8(textures.tile_to(tile, (h, w), off), 0.35 + 0.65 * light, gain)
        if not floor:
            return [img], k, qmin
        levels = [img]
        for _ in range(2):
            prev = levels[-1]
            levels.append(
                cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
            )
        return levels, k, qmin
    if floor:
        pat = textures.pattern(st.floor_kind)
        along, across = st.floor_scale
        pw = max(8, int(round(pat.shape[1] * k / textures.PATTERN_PX_PER_M * along / 4)) * 4)
        ph = max(8, int(round(pat.shape[0] * k / textures.PATTERN_PX_PER_M * across / 4)) * 4)
        tile = 1.0 + st.floor_contrast * (_resized(st.floor_kind, pw, ph) - 0.5)
        grey = textures.tile_to(tile, (h, w), (int(rng.random() * ph), int(rng.random() * pw)))
        grey *= light
        levels = [_colour_u8(grey, _bgr(st.floor_rgb, st))]
        for _ in range(2):
            prev = levels[-1]
            levels.append(
                cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
            )
        return levels, k, qmin
    tsz = max(8, int(round(textures.pattern("plaster").shape[0] * k / textures.PATTERN_PX_PER_M / 4)) * 4)
    grey = textures.tile_to(
        1.0 + 0.012 * _resized("plaster", tsz, tsz), (h, w), tuple((rng.random(2) * tsz).astype(int))
    )
    img = _colour_u8(light * grey, _bgr(st.ceiling_rgb, st))
    # lamps: bright discs with a darker rim
    rim = tuple(float(v) for v in np.clip(_bgr(st.ceiling_rgb, st) * 0.8 * 255, 0, 255))
    for j, p in enumerate(room.lights @ room.tex_frame.T):
        c = (p - qmin) * k - 0.5
        centre = (int(round(c[0] * 16)), int(round(c[1] * 16)))
        rad = max(16, int(round(st.lamp_radius * k * 16)))
        if j < st.fans:  # a ceiling fan: dark blades round the lamp
            blade = 0.55 * k * 16
            for b in range(st.fan_blades):
                ang = 2 * np.pi * b / st.fan_blades + j
                tip = (int(centre[0] + blade * np.cos(ang)), int(centre[1] + blade * np.sin(ang)))
                cv2.line(img, centre, tip, (60, 70, 80), max(1, int(0.1 * k)), cv2.LINE_AA, shift=4)
        cv2.circle(img, centre, rad + max(16, int(0.015 * k * 16)), rim, -1, cv2.LINE_AA, shift=4)
        cv2.circle(img, centre, rad, (250, 253, 255), -1, cv2.LINE_AA, shift=4)
    return [img], k, qmin


def _box_strip(
    box: Box, room: Room, scale: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, float]:
    """Faces (unrolled around the footprint, ``(Hb, Wb, 3)``) and top of a box, BGR uint8."""
    st = room.style
    fp = box.footprint
    lengths, offsets, total = _perimeter(fp)
    k = BOX_PX_PER_M * scale
    wb = max(4, int(np.ceil(total * k)))
    k = wb / total
    hb = max(2, int(np.ceil(box.height * k)))
    pos = (np.arange(wb) + 0.5) / k
    edge = np.clip(np.searchsorted(offsets, pos, side="right") - 1, 0, 3)
    s = pos - offsets[edge]
    e = np.roll(fp, -1, axis=0) - fp
    normal = np.stack([e[:, 1], -e[:, 0]], 1) / lengths[:, None]  # outward (CCW footprint)
    light = np.array([np.cos(st.light_dir), np.sin(st.light_dir)])
    lam = 0.62 + 0.3 * np.clip(normal @ light, -0.3, 1)
    z = box.height - (np.arange(hb) + 0.5) / k
    row_f = 1.0 - 0.35 * np.exp(-z / 0.05) + 0.12 * (z > box.height - 1.5 / k)
    wooden = ("cabinet", "wardrobe", "stand", "kitchen_run", "island", "shelf", "table")
    grain = "grain" if box.kind in wooden else "carpet"
    tex = cv2.resize(_resized(grain, 128, 64), (wb, hb), interpolation=cv2.INTER_LINEAR)
    tex = 1.0 + (0.1 if box.kind in wooden else 0.25) * (tex - tex.mean())
    grey = (row_f[:, None] * lam[edge][None, :]).astype(np.float32) * tex
    if box.kind in ("cabinet", "wardrobe", "stand", "kitchen_run", "island"):
        # door / drawer gaps every ~0.45 m along each face, a plinth line
        n_doors = np.maximum(1, np.round(lengths / 0.45)).astype(int)
        frac = s / lengths[edge] * n_doors[edge]
        gap = np.abs(frac - np.round(frac)) * lengths[edge] / n_doors[edge] < 0.6 / k
        grey[:, gap] *= 0.6
        grey[z < 0.08] *= 0.7
        if box.variant % 2:
            grey[np.abs(z - box.height * 0.55) < 0.6 / k] *= 0.65
    elif box.kind == "shelf":  # shelves every ~35 cm, dark gaps of books between them
        grey *= np.where((np.abs(np.mod(z, 0.35) - 0.175) < 0.15)[:, None], 0.55 + 0.4 * tex, 1.05)
    elif box.kind in ("sofa", "bed"):
        seat = np.abs(z - box.height * (0.55 if box.kind == "sofa" else 0.75)) < 0.8 / k
        grey[seat] *= 0.75
    faces = _colour_u8(grey, _bgr(box.rgb, st))
    # the top: a parallelogram param (a, b) in [0, 1]^2 along the footprint's two first edges
    tw = max(4, int(np.ceil(lengths[0] * k)))
    th = max(4, int(np.ceil(lengths[3] * k)))
    top_tex = cv2.resize(_resized(grain, 128, 128), (tw, th), interpolation=cv2.INTER_LINEAR)
    top_grey = (1.08 + (0.1 if box.kind != "bed" else 0.2) * (top_tex - top_tex.mean())).astype(np.float32)
    top_grey[:1] *= 0.9
    top_grey[-1:] *= 1.05
    top_rgb = np.asarray(box.rgb) if box.kind != "bed" else np.array([0.92, 0.9, 0.86])
    if box.kind in ("kitchen_run", "island"):
        top_rgb = np.array([0.82, 0.8, 0.76]) if box.variant % 2 else np.array([0.25, 0.24, 0.24])
    top = _colour_u8(top_grey, _bgr(top_rgb, st))
    return faces, top, k


# --------------------------------------------------------------------------------------
# The renderer
# --------------------------------------------------------------------------------------
def render_room(room: Room, width: int, layers: str = "rgb", degrade: bool = True) -> np.ndarray:
    """Render ``room`` as a ``(width/2, width)`` panorama.

    Args:
        room: the room spec.
        width: panorama width (a multiple of 32).
        layers: ``"rgb"`` -> uint8 ``(H, W, 3)`` RGB; ``"labels"`` -> uint8 ``(H, W)`` with
            0 ceiling, 1 wall, 2 floor (the layout, i.e. the ground truth);
            ``"labels_furniture"`` -> the same with 3 on furniture.
        degrade: apply the camera model (nadir shadow, noise, blur, JPEG) to ``"rgb"``.
    """
    width = check_width(width)
    if layers not in LAYERS:
        raise ValueError(f"unknown layers {layers!r}; choose one of {', '.join(LAYERS)}")
    grid = _grid(width)
    h = width // 2
    hcam, hc = room.camera_height, room.ceiling_height
    floor_lat, ceil_lat, depth = geometry.polygon_columns(room.polygon, width, hcam, hc)
    if not np.all(np.isfinite(depth)):
        raise ValueError("render_room: some column sees no wall (is the camera inside the room?)")
    f_start = _rows_below(grid, floor_lat)  # (W,) first floor row
    c_end = _rows_above(grid, ceil_lat)  # (W,) rows [0, c_end) are ceiling
    rows = grid.rows

    if layers != "rgb":
        labels = np.where(rows >= f_start[None, :], LABEL_FLOOR, LABEL_WALL).astype(np.uint8)
        labels[rows < c_end[None, :]] = LABEL_CEILING
        if layers == "labels_furniture":
            for box in _sorted_boxes(room):
                for c0, r0, mask, *_ in _box_pixels(room, box, grid, depth):
                    labels[r0 : r0 + mask.shape[0], c0 : c0 + mask.shape[1]][mask] = LABEL_FURNITURE
        return labels

    scale = max(width / 1024.0, 0.25)  # texel densities follow the panorama's resolution
    rng = np.random.default_rng([room.seed])  # scene choices: the same at every width
    st = room.style
    atlas = _Atlas()
    wall_img, kw = _wall_strip(room, scale, rng)
    wall1 = cv2.resize(
        wall_img, (wall_img.shape[1] // 2, wall_img.shape[0] // 2), interpolation=cv2.INTER_AREA
    )
    i_w0, i_w1 = atlas.add(_pad(wall_img, wrap_x=True)), atlas.add(_pad(wall1, wrap_x=True))
    floor_levels, kf, fq0 = _surface(room, scale, rng, floor=True)
    i_f = [atlas.add(_pad(im)) for im in floor_levels]
    ceil_levels, kc, cq0 = _surface(room, scale, rng, floor=False)
    i_c = atlas.add(_pad(ceil_levels[0]))
    boxes = _sorted_boxes(room)
    box_regions = []
    for box in boxes:
        faces, top, kb = _box_strip(box, room, scale, rng)
        box_regions.append((atlas.add(_pad(faces, wrap_x=True)), atlas.add(_pad(top)), kb, top.shape))
    tex, origins = atlas.pack()

    delta = 2.0 * np.pi / width  # angular size of a pixel
    # ---- floor and ceiling: texture coordinates r(row) * dir(col) in the texture frame
    dq = (grid.dirs @ room.tex_frame.T).astype(np.float32)  # (W, 2)
    lat = grid.lat
    below = lat < 0
    with np.errstate(divide="ignore"):
        r = np.where(below, hcam / np.tan(np.abs(lat)), (hc - hcam) / np.tan(np.abs(lat)))
    r = np.minimum(r, MAX_DEPTH_M)
    foot = np.sqrt(delta * (r**2 + hcam**2) / hcam * r * delta)  # pixel footprint on the floor (m)
    level = np.clip(np.floor(np.log2(np.maximum(foot * kf, 1e-9) / 1.2)), 0, 2).astype(int)
    kk = np.where(below, kf / 2.0**level, kc)  # texels per metre per row
    ox = np.empty(h)
    oy = np.empty(h)
    for lv in range(3):
        sel = below & (level == lv)
        ox[sel] = origins[i_f[lv]][0] - fq0[0] * kk[sel] - 0.5
        oy[sel] = origins[i_f[lv]][1] - fq0[1] * kk[sel] - 0.5
    ox[~below] = origins[i_c][0] - cq0[0] * kc - 0.5
    oy[~below] = origins[i_c][1] - cq0[1] * kc - 0.5
    rk = (r * kk).astype(np.float32)
    map_x = np.multiply.outer(rk, dq[:, 0])  # (H, W)
    map_x += ox.astype(np.float32)[:, None]
    map_y = np.multiply.outer(rk, dq[:, 1])
    map_y += oy.astype(np.float32)[:, None]

    # ---- walls: (perimeter position, height) into the strip, mip level per column
    t, edge, u = wall_hits(room.polygon, grid.dirs)
    lengths, offsets, _ = _perimeter(room.polygon)
    perim = offsets[np.maximum(edge, 0)] + u * lengths[np.maximum(edge, 0)]
    lvl1 = depth * delta * kw > 1.5
    kcol = np.where(lvl1, kw / 2.0, kw)
    oxc = np.where(lvl1, origins[i_w1][0], origins[i_w0][0])
    oyc = np.where(lvl1, origins[i_w1][1], origins[i_w0][1])
    wx = (oxc + perim * kcol - 0.5).astype(np.float32)  # (W,)
    dk = (depth * kcol).astype(np.float32)
    wy0 = (oyc + (hc - hcam) * kcol - 0.5).astype(np.float32)
    # only rows [b0, b1) hold wall pixels: rows above are all ceiling, rows below all floor
    b0, b1 = int(c_end.min()), int(f_start.max())
    band = rows[b0:b1]
    is_wall = (band >= c_end[None, :]) & (band < f_start[None, :])  # (b1 - b0, W)
    wall_y = np.multiply.outer(-grid.tan[b0:b1], dk)
    wall_y += wy0[None, :]
    np.copyto(map_x[b0:b1], np.broadcast_to(wx[None, :], wall_y.shape), where=is_wall)
    np.copyto(map_y[b0:b1], wall_y, where=is_wall)

    # ---- furniture, far to near, overwriting what it hides
    for box, (i_faces, i_top, kb, tshape) in zip(boxes, box_regions, strict=True):
        flen, foff, _ = _perimeter(box.footprint)
        fp = box.footprint
        inv = np.linalg.inv(np.stack([fp[1] - fp[0], fp[3] - fp[0]], 1))  # world -> top (a, b)
        ab0 = inv @ fp[0]
        for c0, r0, mask, on_top, tin, face, fu in _box_pixels(room, box, grid, depth):
            nr, nc = mask.shape
            fx = (origins[i_faces][0] + (foff[face] + fu * flen[face]) * kb - 0.5).astype(np.float32)
            fy = np.multiply.outer(-grid.tan[r0 : r0 + nr], (tin * kb).astype(np.float32))
            fy += np.float32(origins[i_faces][1] + (box.height - hcam) * kb - 0.5)
            # top: parallelogram coordinates (a, b) of the point r_top(row) * dir(col)
            ab_dir = (grid.dirs[c0 : c0 + nc] @ inv.T).astype(np.float32)  # (C, 2)
            sub_lat = np.minimum(lat[r0 : r0 + nr], -1e-6)
            rt = np.clip((hcam - box.height) / np.tan(-sub_lat), 0, MAX_DEPTH_M).astype(np.float32)
            tx = np.multiply.outer(rt * np.float32(tshape[1]), ab_dir[:, 0])
            tx += np.float32(origins[i_top][0] - 0.5 - ab0[0] * tshape[1])
            ty = np.multiply.outer(rt * np.float32(tshape[0]), ab_dir[:, 1])
            ty += np.float32(origins[i_top][1] - 0.5 - ab0[1] * tshape[0])
            np.copyto(tx, np.broadcast_to(fx[None, :], tx.shape), where=~on_top)
            np.copyto(ty, fy, where=~on_top)
            np.copyto(map_x[r0 : r0 + nr, c0 : c0 + nc], tx, where=mask)
            np.copyto(map_y[r0 : r0 + nr, c0 : c0 + nc], ty, where=mask)

    img = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if not degrade:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    camera_rng = np.random.default_rng([room.seed, width])
    return _camera(cv2.cvtColor(img, cv2.COLOR_BGRA2BGR), st, width, camera_rng, grid)


def _sorted_boxes(room: Room) -> list[Box]:
    """Furniture far to near (painter's order)."""
    return sorted(room.boxes, key=lambda b: -float(np.linalg.norm(b.footprint, axis=1).min()))


def _box_pixels(room: Room, box: Box, grid: _Grid, depth: np.ndarray) -> list[tuple]:
    """Where a box covers the panorama, as spans of contiguous columns.

    Each span is ``(c0, r0, mask, on_top, t_in, face, u)``: columns ``c0 + j`` and rows
    ``r0 + i`` of the ``(rows, cols)`` bool ``mask`` are the box, ``on_top`` marks its top
    face; ``t_in``, ``face`` and ``u`` (per column) locate the entry hit on the faces.
    A box subtends less than half a turn, so it spans one column range, or two where it
    straddles the image seam.
    """
    tin, tout, face, fu = _box_hits(box.footprint, grid.dirs)
    vis = np.isfinite(tin) & (tin < depth)
    if not vis.any():
        return []
    cols = np.flatnonzero(vis)
    width = len(depth)
    gaps = np.diff(cols)
    if len(gaps) and gaps.max() > width // 2:  # straddles the seam: two ranges
        g = int(np.argmax(gaps))
        ranges = [(0, int(cols[g]) + 1), (int(cols[g + 1]), width)]
    else:
        ranges = [(int(cols[0]), int(cols[-1]) + 1)]
    hcam, hb = room.camera_height, box.height
    spans = []
    for c0, c1 in ranges:
        v = vis[c0:c1]
        t_in = np.where(v, tin[c0:c1], 1.0)
        t_out = np.where(v, tout[c0:c1], 1.0)
        lat_bot = np.arctan2(-hcam, t_in)
        lat_face = np.arctan2(hb - hcam, t_in)
        lat_top = np.arctan2(hb - hcam, t_out) if hb < hcam else lat_face
        first = np.where(v, _rows_above(grid, lat_top), 0)  # rows [first, bottom) are the box
        bottom = np.where(v, _rows_below(grid, lat_bot), 0)
        face_start = _rows_above(grid, lat_face)
        r0, r1 = int(first[v].min()), int(bottom[v].max())
        if r1 <= r0:
            continue
        rr = np.arange(r0, r1, dtype=np.int32)[:, None]
        mask = (rr >= first[None, :]) & (rr < bottom[None, :])
        on_top = rr < face_start[None, :]
        spans.append((c0, r0, mask, on_top, t_in, face[c0:c1], fu[c0:c1]))
    return spans


def _camera(img: np.ndarray, st: Style, width: int, rng: np.random.Generator, grid: _Grid) -> np.ndarray:
    """Nadir shadow of the camera mount, lens blur, sensor noise and JPEG: BGR uint8 in, RGB out."""
    h = width // 2
    if st.nadir:
        lat_deg = np.degrees(grid.lat)
        r0 = int(np.searchsorted(-lat_deg, -(st.nadir_lat_deg + 2.0)))
        if r0 < h:
            a = np.clip((st.nadir_lat_deg + 2.0 - lat_deg[r0:]) / 2.0, 0, 1).astype(np.float32)[:, None, None]
            img[r0:] = (img[r0:] * (1 - 0.8 * a) + 25.0 * a).astype(np.uint8)
    sigma = st.blur * width / 1024.0
    if sigma >= 0.25:
        k = 3 if sigma < 0.7 else 5
        img = cv2.GaussianBlur(img, (k, k), sigma)
    if st.noise > 0:
        noise = _noise_image(width)
        oy, ox = (int(v) for v in rng.integers(0, 32, 2))
        alpha = st.noise / NOISE_STD_U8
        img = cv2.addWeighted(img, 1.0, noise[oy : oy + h, ox : ox + width], alpha, -128.0 * alpha)
    if st.jpeg:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(st.jpeg)])
        if ok:
            return cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
