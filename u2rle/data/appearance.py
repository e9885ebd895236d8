"""Real appearance for synthetic rooms: a bank of metric textures cut from annotated panoramas.

Built at run time from any annotated source the loaders read (``zind:PATH``,
``horizonnet:PATH``), never shipped: the pixels stay in the user's folder and in a local
cache. Every texture is metric, so the renderer can lay it on a room of any size:

- **walls**: the strip between the annotated ceiling and floor boundaries of one wall,
  unwrapped into a ``(height, distance along the wall)`` rectangle at
  :data:`WALL_PX_PER_M` texels per metre; row 0 is the ceiling line, the last row the floor
  line; only the part of the wall the camera sees (ray cast against the layout) is kept;
- **floors** / **ceilings**: pixels inverse-projected onto the floor plane
  (``z = -camera_height``) or the ceiling plane (``z = ceiling - camera``), cut to the
  largest square that lies inside the visible floor, away from the walls and from the
  camera's nadir and from anything much brighter or darker than the surface around it
  (lamps, fans, vents: :data:`OUTLIER_LEVELS`), at :data:`FLOOR_PX_PER_M` / :data:`CEIL_PX_PER_M`;
- **doors** / **windows**: the rectangles ZInD annotates (``layout_visible`` ``doors`` and
  ``windows``: two floor-plan end points and a ``(bottom, top)`` height pair, in camera
  heights relative to the camera), unwrapped like walls.

Frame and angles: :mod:`u2rle.geometry` (``theta = atan2(-x, y)``, latitude positive up).

A bank is content-addressed: its key hashes the source files (annotation files and every
image used, by size and modification time, and their paths), the selected rooms, the
build parameters and :data:`BANK_VERSION`. It is cached as ``<cache>/<key>.npz``
(default ``$U2RLE_APPEARANCE_CACHE`` or ``~/.cache/u2rle/appearance``).

Leak protection: a bank records the rooms it was cut from (:func:`room_id`: ZInD
``home/floor/complete_room``, one room per pano for HorizonNet folders);
:func:`check_disjoint` raises when those overlap the rooms of an evaluation spec.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from u2rle import geometry
from u2rle.data.sample import LayoutSample

__all__ = [
    "BANK_VERSION",
    "WALL_PX_PER_M",
    "FLOOR_PX_PER_M",
    "CEIL_PX_PER_M",
    "AppearanceBank",
    "AppearanceLeak",
    "zind_wall_features",
    "build_bank",
    "open_bank",
    "load_bank",
    "bank_key",
    "room_id",
    "rooms_of",
    "check_disjoint",
    "unwrap_wall",
    "plane_texture",
    "default_cache_dir",
    "parse_source",
    "floor_edge_contrast",
    "edge_absent_rate",
    "EDGE_ABSENT_LEVELS",
]

log = logging.getLogger(__name__)

BANK_VERSION = "bank-2"  # bump whenever the textures cut from a given source change
WALL_PX_PER_M = 64.0
FLOOR_PX_PER_M = 96.0
CEIL_PX_PER_M = 48.0
SOURCE_WIDTH = 2048  # panoramas are read at this width (ZInD's own)
MAX_WALL_DIST_M = 6.0  # farther walls are too coarse in the source to give 64 texels per metre
MIN_WALL_RUN_M = 0.6
MAX_PLANE_RADIUS_M = 3.5
NADIR_RADIUS_FRAC = 0.3  # floor within this many camera heights of the nadir is the tripod
PLANE_WALL_MARGIN_M = 0.35
MIN_PLANE_SIDE_M = 0.6
MAX_PLANE_SIDE_M = 2.5
OUTLIER_LEVELS = 28.0  # plane texels this far (8-bit grey) from the local mean are fixtures, not surface


class AppearanceLeak(ValueError):
    """An appearance source shares rooms with the rooms a model is tested on."""


@dataclass
class AppearanceBank:
    """Metric textures (uint8 RGB) and where they came from.

    Attributes:
        key: the content hash (also the cache file's name).
        walls: ``(H, L, 3)`` images, ``H = ceiling height x WALL_PX_PER_M`` rows from the
            ceiling line down to the floor line, ``L`` texels along the wall.
        floors, ceilings: square ``(S, S, 3)`` images in floor-plane metres.
        doors, windows: ``(h, w, 3)`` unwrapped openings at ``WALL_PX_PER_M``.
        wall_info: per wall ``{"pano", "edge", "s0", "s1", "ceiling_height"}`` (metres along
            the edge of the source layout, the texture's first and last texel edges).
        rooms: the source rooms, sorted; panos: the source panos, sorted.
    """

    key: str
    walls: list[np.ndarray] = field(default_factory=list)
    floors: list[np.ndarray] = field(default_factory=list)
    ceilings: list[np.ndarray] = field(default_factory=list)
    doors: list[np.ndarray] = field(default_factory=list)
    windows: list[np.ndarray] = field(default_factory=list)
    wall_info: list[dict[str, Any]] = field(default_factory=list)
    rooms: tuple[str, ...] = ()
    panos: tuple[str, ...] = ()
    source: str = ""

    KINDS = ("walls", "floors", "ceilings", "doors", "windows")

    def counts(self) -> dict[str, int]:
        return {k: len(getattr(self, k)) for k in self.KINDS}

    def save(self, path: str | Path) -> None:
        """Write the bank as one uncompressed ``.npz`` (atomic rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f"{k}_{i}": img for k in self.KINDS for i, img in enumerate(getattr(self, k))}
        meta = {"key": self.key, "counts": self.counts(), "wall_info": self.wall_info, "rooms": list(self.rooms),
                "panos": list(self.panos), "source": self.source, "version": BANK_VERSION}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> AppearanceBank:
        path = Path(path)
        try:
            with np.load(path) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                bank = cls(meta["key"], wall_info=meta["wall_info"], rooms=tuple(meta["rooms"]),
                           panos=tuple(meta["panos"]), source=meta.get("source", ""))
                for k in cls.KINDS:
                    setattr(bank, k, [z[f"{k}_{i}"] for i in range(meta["counts"][k])])
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable appearance bank ({exc})") from exc
        return bank


# --------------------------------------------------------------------------------------
# Geometry: unwrapping walls and planes out of a panorama
# --------------------------------------------------------------------------------------
def _sample(img: np.ndarray, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Bilinear samples of a panorama at longitudes / latitudes (any equal shapes)."""
    h, w = img.shape[:2]
    pad = 2
    padded = cv2.copyMakeBorder(img, 0, 0, pad, pad, cv2.BORDER_WRAP)
    mx = np.mod(geometry.lon_to_col(lon, w) + 0.5, w) - 0.5 + pad
    my = geometry.lat_to_row(lat, h)
    return cv2.remap(padded, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def unwrap_wall(
    img: np.ndarray, a: np.ndarray, b: np.ndarray, camera_height: float, z0: float, z1: float,
    px_per_m: float = WALL_PX_PER_M, s0: float = 0.0, s1: float | None = None,
) -> np.ndarray:
    """The vertical rectangle over segment ``a -> b`` between heights ``z0 < z1`` (metres above the floor).

    Texel ``(i, j)`` is the point ``a + (s0 + (j + 0.5) / k) * (b - a) / |b - a|`` at height
    ``z1 - (i + 0.5) / k`` (row 0 at the top), ``k = px_per_m``; returns ``(rows, cols, 3)``
    sampled bilinearly from the panorama ``img`` (camera at the origin, ``camera_height``
    above the floor). ``s1`` defaults to the segment's length.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    s1 = length if s1 is None else s1
    cols = max(1, int(round((s1 - s0) * px_per_m)))
    rows = max(1, int(round((z1 - z0) * px_per_m)))
    s = s0 + (np.arange(cols) + 0.5) / px_per_m
    p = a[None, :] + (s / length)[:, None] * (b - a)[None, :]  # (cols, 2)
    lon = geometry.xy_to_lon(p)
    dist = np.linalg.norm(p, axis=1)
    z = z1 - (np.arange(rows) + 0.5) / px_per_m - camera_height  # relative to the camera
    lat = np.arctan2(z[:, None], dist[None, :])
    return _sample(img, np.broadcast_to(lon[None, :], lat.shape), lat)


def plane_texture(
    img: np.ndarray, polygon: np.ndarray, plane_z: float, px_per_m: float, occluders: Sequence[np.ndarray] = (),
) -> np.ndarray | None:
    """The largest clean square of the floor (``plane_z < 0``) or ceiling (``> 0``) plane.

    ``plane_z`` is the plane's height relative to the camera (metres). Texels must lie
    inside the layout by :data:`PLANE_WALL_MARGIN_M`, within :data:`MAX_PLANE_RADIUS_M`
    of the camera, outside the nadir disc (floor only) and in view (ray cast). Returns
    ``(S, S, 3)`` with texel ``(i, j)`` at ``(x0 + (j + 0.5) / k, y1 - (i + 0.5) / k)``
    (north up), or ``None`` when no square of :data:`MIN_PLANE_SIDE_M` fits.
    """
    k = px_per_m
    r = MAX_PLANE_RADIUS_M
    n = int(round(2 * r * k))
    c = (np.arange(n) + 0.5) / k - r
    xx, yy = np.meshgrid(c, -c)  # row 0 is north (+y)
    mask = np.zeros((n, n), np.uint8)
    pts = np.round((np.asarray(polygon) * np.array([1.0, -1.0]) + r) * k * 8 - 4).astype(np.int32)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=3)
    for occ in occluders:
        q = np.round((np.asarray(occ) * np.array([1.0, -1.0]) + r) * k * 8 - 4).astype(np.int32)
        cv2.fillPoly(mask, [q], 0, lineType=cv2.LINE_8, shift=3)
    rad = np.hypot(xx, yy)
    ok = mask.astype(bool) & (rad <= r)
    if plane_z < 0:
        ok &= rad >= NADIR_RADIUS_FRAC * abs(plane_z) + 0.1
    ok = cv2.erode(ok.astype(np.uint8), np.ones((3, 3), np.uint8),
                   iterations=max(1, int(round(PLANE_WALL_MARGIN_M * k)))).astype(bool)
    # in view: nearer than the wall hit along its direction (the visible layout is star-shaped)
    if ok.any():
        lon = geometry.xy_to_lon(np.stack([xx[ok], yy[ok]], 1))
        depth = geometry.raycast_depth(polygon, lon, occluders)
        sub = ok.copy()
        sub[ok] = rad[ok] < depth - PLANE_WALL_MARGIN_M
        ok = sub
    if not ok.any():
        return None
    # no fixtures, vents, fans or stains: texels far from the plane's typical brightness
    # (after dividing out its slow light gradient) are excluded with a margin
    lon_all = geometry.xy_to_lon(np.stack([xx, yy], -1))
    disc = _sample(img, lon_all, np.arctan2(plane_z, np.maximum(rad, 1e-6)))
    grey = cv2.cvtColor(disc, cv2.COLOR_RGB2GRAY).astype(np.float32)
    wsum = cv2.GaussianBlur(ok.astype(np.float32), (0, 0), 0.4 * k)
    low = cv2.GaussianBlur(grey * ok, (0, 0), 0.4 * k) / np.maximum(wsum, 1e-3)
    dev = np.abs(grey - low) > OUTLIER_LEVELS
    dev = cv2.dilate(dev.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=max(1, int(0.12 * k)))
    ok &= ~dev.astype(bool)
    # the largest fully valid square: chessboard distance to the nearest invalid texel
    dist = cv2.distanceTransform(np.pad(ok.astype(np.uint8), 1), cv2.DIST_C, 3)[1:-1, 1:-1]
    side = int(min(2 * dist.max() - 1, MAX_PLANE_SIDE_M * k))
    if side < MIN_PLANE_SIDE_M * k:
        return None
    i, j = np.unravel_index(int(np.argmax(dist)), dist.shape)
    half = side // 2
    i0, j0 = i - half, j - half
    x = (j0 + np.arange(side) + 0.5) / k - r
    y = r - (i0 + np.arange(side) + 0.5) / k
    gx, gy = np.meshgrid(x, y)
    lon = geometry.xy_to_lon(np.stack([gx, gy], -1))
    lat = np.arctan2(plane_z, np.hypot(gx, gy))
    return _sample(img, lon, lat)


def _visible_runs(polygon: np.ndarray, occluders: Sequence[np.ndarray], edge: int, k: float,
                  max_dist: float) -> list[tuple[float, float]]:
    """Intervals ``(s0, s1)`` (metres along ``edge``) the camera sees, nearer than ``max_dist``."""
    a = polygon[edge]
    b = polygon[(edge + 1) % len(polygon)]
    length = float(np.linalg.norm(b - a))
    n = int(length * k)
    if n < 2:
        return []
    s = (np.arange(n) + 0.5) / k
    p = a[None] + (s / length)[:, None] * (b - a)[None]
    dist = np.linalg.norm(p, axis=1)
    depth = geometry.raycast_depth(polygon, geometry.xy_to_lon(p), occluders)
    vis = (np.abs(dist - depth) < 0.02 + 0.01 * dist) & (dist < max_dist)
    # walls seen at a grazing angle carry little texture: keep views within 70 deg of the normal
    e = (b - a) / length
    normal = np.array([-e[1], e[0]])
    vis &= np.abs(p @ normal) / np.maximum(dist, 1e-9) > np.cos(np.radians(70))
    runs = []
    idx = np.flatnonzero(np.diff(np.concatenate([[0], vis.astype(int), [0]])))
    for i0, i1 in zip(idx[::2], idx[1::2], strict=True):
        if (i1 - i0) / k >= MIN_WALL_RUN_M:
            runs.append((float(i0 / k), float(i1 / k)))
    return runs


# --------------------------------------------------------------------------------------
# Sources, rooms, keys
# --------------------------------------------------------------------------------------
def room_id(sample: LayoutSample) -> str:
    """The room a sample shows: ZInD ``home/floor/complete_room``; otherwise the sample name."""
    pano = sample.meta.get("pano") if sample.meta else None
    if isinstance(pano, str) and pano.count("/") >= 4:
        return "/".join(pano.split("/")[:3])
    return sample.name


def rooms_of(samples: Iterable[LayoutSample]) -> set[str]:
    return {room_id(s) for s in samples}


def parse_source(source: str) -> str:
    """An appearance source as a data spec: ``;`` separates its options inside a synthetic spec.

    ``zind:PATH;split_seed=2;selection=all`` -> ``zind:PATH,split_seed=2,selection=all``.
    """
    spec = str(source).replace(";", ",")
    name = spec.partition(":")[0]
    if name not in ("zind", "horizonnet"):
        raise ValueError(f"appearance source {source!r}: must be a zind:PATH or horizonnet:PATH data spec")
    return spec


def default_cache_dir() -> Path:
    env = os.environ.get("U2RLE_APPEARANCE_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "u2rle" / "appearance"


def _file_id(path: Path) -> list[Any]:
    st = path.stat()
    return [str(path.resolve()), st.st_size, st.st_mtime_ns]


def _select(source: str, split: str | None, rooms: Sequence[str] | None) -> list[LayoutSample]:
    from u2rle.data import open_spec

    spec = parse_source(source)
    overrides: dict[str, Any] = {}
    if split not in (None, "all"):
        overrides["split"] = split
    samples = list(open_spec(spec, **overrides))
    if rooms:
        wanted = set(rooms)
        samples = [s for s in samples if room_id(s) in wanted]
        missing = wanted - rooms_of(samples)
        if missing:
            raise ValueError(f"appearance source {source!r} (split {split}): no usable pano of rooms "
                             f"{sorted(missing)}")
    if not samples:
        raise ValueError(f"appearance source {source!r} (split {split}): no usable panorama")
    return samples


def _annotation_files(samples: Sequence[LayoutSample]) -> list[Path]:
    out = set()
    for s in samples:
        if s.image_path is not None:
            out.add(s.image_path)
            for cand in (s.image_path.parent.parent / "zind_data.json",
                         s.image_path.parent.parent / "label_cor" / (s.image_path.stem + ".txt")):
                if cand.is_file():
                    out.add(cand)
    return sorted(out)


def bank_key(samples: Sequence[LayoutSample], params: dict[str, Any]) -> str:
    """Content hash of a bank: source files (path, size, mtime), panos, parameters, version."""
    blob = {
        "version": BANK_VERSION,
        "params": params,
        "panos": sorted(s.name for s in samples),
        "files": [_file_id(p) for p in _annotation_files(samples)],
        "densities": [WALL_PX_PER_M, FLOOR_PX_PER_M, CEIL_PX_PER_M, SOURCE_WIDTH, MAX_WALL_DIST_M],
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:24]


def zind_wall_features(
    sample: LayoutSample, kinds: Sequence[str] = ("doors", "windows")
) -> dict[str, list[tuple[np.ndarray, np.ndarray, float, float]]]:
    """A ZInD sample's annotated ``doors``, ``windows`` and/or ``openings`` (wall-less gaps
    into a neighbouring space), from the layout it was loaded with: per kind, ``(a, b, z0,
    z1)``, the end points on the floor plane in metres (the sample's frame) and the heights
    above the floor. Empty lists for a sample that is not from ZInD."""
    out: dict[str, list] = {k: [] for k in kinds}
    pano = sample.meta.get("pano") if sample.meta else None
    if sample.image_path is None or not isinstance(pano, str):
        return out
    json_path = sample.image_path.parent.parent / "zind_data.json"
    if not json_path.is_file():
        return out
    data = _read_json(str(json_path))
    _, floor, cr, pr, pid = pano.split("/")
    try:
        entry = data["merger"][floor][cr][pr][pid]
    except KeyError:
        return out
    layout = entry.get(sample.meta.get("geometry", "layout_visible")) or {}
    m = float(sample.meta["m_per_unit"])
    for kind in kinds:
        pts = np.asarray(layout.get(kind) or [], dtype=np.float64).reshape(-1, 2)
        for i in range(0, len(pts) - 2, 3):
            a, b, (zb, zt) = pts[i] * m, pts[i + 1] * m, pts[i + 2] * m
            z0, z1 = zb + sample.camera_height_m, zt + sample.camera_height_m
            if z1 - z0 > 0.3 and np.linalg.norm(b - a) > 0.3:
                out[kind].append((a, b, max(0.0, z0), min(sample.ceiling_height_m, z1)))
    return out


@lru_cache(maxsize=8)
def _read_json(path: str) -> dict:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _cut(sample: LayoutSample, bank: AppearanceBank) -> None:
    """Add one panorama's textures to ``bank``."""
    img = sample.load_image(SOURCE_WIDTH)
    poly = np.asarray(sample.polygon_m, np.float64)
    occ = sample.occluders_m
    hcam, hc = sample.camera_height_m, sample.ceiling_height_m
    for edge in range(len(poly)):
        a, b = poly[edge], poly[(edge + 1) % len(poly)]
        for s0, s1 in _visible_runs(poly, occ, edge, WALL_PX_PER_M, MAX_WALL_DIST_M):
            bank.walls.append(unwrap_wall(img, a, b, hcam, 0.0, hc, WALL_PX_PER_M, s0, s1))
            bank.wall_info.append({"pano": sample.name, "edge": edge, "s0": s0, "s1": s1, "ceiling_height": hc})
    fl = plane_texture(img, poly, -hcam, FLOOR_PX_PER_M, occ)
    if fl is not None:
        bank.floors.append(fl)
    ce = plane_texture(img, poly, hc - hcam, CEIL_PX_PER_M, occ)
    if ce is not None:
        bank.ceilings.append(ce)
    for kind, items in zind_wall_features(sample).items():
        for a, b, z0, z1 in items:
            mid = 0.5 * (a + b)
            depth = geometry.raycast_depth(poly, geometry.xy_to_lon(mid[None]), occ)[0]
            if abs(np.linalg.norm(mid) - depth) > 0.15 or np.linalg.norm(mid) > MAX_WALL_DIST_M:
                continue  # hidden or off the visible layout
            getattr(bank, kind).append(unwrap_wall(img, a, b, hcam, z0, z1, WALL_PX_PER_M))


def build_bank(source: str, split: str | None = "train", rooms: Sequence[str] | None = None) -> AppearanceBank:
    """Cut a bank from every usable pano of ``source`` in ``split`` (and ``rooms``), uncached."""
    samples = _select(source, split, rooms)
    params = {"source": parse_source(source), "split": split, "rooms": sorted(rooms) if rooms else None}
    bank = AppearanceBank(bank_key(samples, params), source=parse_source(source))
    for s in sorted(samples, key=lambda s: s.name):
        _cut(s, bank)
    bank.rooms = tuple(sorted(rooms_of(samples)))
    bank.panos = tuple(sorted(s.name for s in samples))
    if not bank.walls:
        raise ValueError(f"appearance source {source!r}: no wall could be unwrapped from {len(samples)} panos")
    return bank


def open_bank(
    source: str, split: str | None = "train", rooms: Sequence[str] | None = None,
    cache_dir: str | Path | None = None,
) -> tuple[AppearanceBank, Path]:
    """The bank of ``source`` (built once, then read from ``cache_dir/<key>.npz``) and its file."""
    samples = _select(source, split, rooms)
    params = {"source": parse_source(source), "split": split, "rooms": sorted(rooms) if rooms else None}
    key = bank_key(samples, params)
    path = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
    path = path / f"{key}.npz"
    if path.is_file():
        try:
            return load_bank(str(path)), path
        except ValueError as exc:
            log.warning("rebuilding the appearance bank: %s", exc)
    bank = build_bank(source, split, rooms)
    if bank.key != key:  # pragma: no cover - a source file changed while building
        raise RuntimeError(f"appearance source {source!r} changed while the bank was built")
    bank.save(path)
    load_bank.cache_clear()
    log.info("appearance bank %s: %s from %d rooms -> %s", key, bank.counts(), len(bank.rooms), path)
    return bank, path


@lru_cache(maxsize=4)
def load_bank(path: str) -> AppearanceBank:
    """A bank file, read once per process (the renderer's entry point)."""
    return AppearanceBank.load(path)


def check_disjoint(bank_rooms: Iterable[str], test_spec: str, split: str | None = "test") -> set[str]:
    """Raise :class:`AppearanceLeak` when the bank's rooms overlap the rooms of ``test_spec``.

    Returns the test rooms. ``test_spec`` is any data spec (``zind:PATH,...``); ``split``
    is the split it is evaluated on.
    """
    from u2rle.data import open_spec

    test = rooms_of(open_spec(test_spec, **({"split": split} if split else {})))
    shared = set(bank_rooms) & test
    if shared:
        raise AppearanceLeak(f"appearance bank overlaps the test rooms of {test_spec!r} (split {split}): "
                             f"{sorted(shared)}; build it from the training rooms only "
                             "(appearance_split=train, or appearance_rooms= without these)")
    return test


# --------------------------------------------------------------------------------------
# Occlusion of the floor-wall line (the statistic the clutter is matched on)
# --------------------------------------------------------------------------------------
EDGE_ABSENT_LEVELS = 10.0  # contrast below this (8-bit levels) counts as no floor-line evidence


def edge_absent_rate(samples: Iterable[LayoutSample], width: int = 1024,
                     threshold: float = EDGE_ABSENT_LEVELS) -> float:
    """Fraction of all columns of ``samples`` whose floor-wall line shows no edge (see below)."""
    c = [floor_edge_contrast(s.load_image(width), s.columns(width)[0]) for s in samples]
    return float(np.mean(np.concatenate(c) < threshold))


def floor_edge_contrast(img: np.ndarray, floor_lat: np.ndarray, band_px: int = 4) -> np.ndarray:
    """Per-column contrast across the annotated floor-wall line, ``(W,)`` in 8-bit levels.

    For each column, the mean colour in ``band_px`` rows just above the line minus the
    mean just below it (Euclidean over RGB), after a light blur, with a gap of one row
    either side (so a line that is a few pixels off still counts). Low where the line has
    no image evidence: hidden by furniture or cabinets, or floor and wall alike.
    """
    h, w = img.shape[:2]
    g = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    row = geometry.lat_to_row(floor_lat, h)
    r = np.clip(np.round(row).astype(int), band_px + 2, h - band_px - 3)
    cols = np.arange(w)
    above = np.mean([g[r - 2 - i, cols] for i in range(band_px)], axis=0)
    below = np.mean([g[r + 2 + i, cols] for i in range(band_px)], axis=0)
    return np.linalg.norm(above - below, axis=1)
