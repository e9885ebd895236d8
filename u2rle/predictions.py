"""Cached per-column predictions of both stages, so merge policies are re-scored offline.

A :class:`PredictionSet` holds, for one evaluation split, the ground truth and the
per-column outputs of the initial stage (floor boundary mean and standard deviation,
ceiling boundary, depth head) and, optionally, of the refinement stage. Merge policies
(:mod:`u2rle.merge`) and metrics (:mod:`u2rle.metrics`) work on it without a forward pass.

Tensor contract (N samples, W columns, latitudes in radians, positive up, at the column
centres of :func:`u2rle.geometry.column_lons`; depths are horizontal distances in metres)::

    names                (N,)     str
    camera_height_m      (N,)     camera height above the floor
    ceiling_height_m     (N,)     floor-to-ceiling height
    gt_floor_lat         (N, W)   ground-truth floor boundary (< 0)
    gt_ceil_lat          (N, W)   ground-truth ceiling boundary (> 0)
    gt_depth_m           (N, W)   ground-truth wall distance
    valid                (N, W)   bool, columns that count in per-column metrics
    gt_polygons          list of N (M_i, 2) floor polygons, metres, camera at the origin
    init_floor_lat       (N, W)   initial stage: floor boundary mean mu
    init_sigma_lat       (N, W)   initial stage: floor boundary standard deviation sigma
    init_ceil_lat        (N, W)   initial stage: ceiling boundary          (may be None)
    init_depth_m         (N, W)   initial stage: depth head                (may be None)
    ref_floor_lat        (N, W)   refinement stage: floor boundary         (may be None)
    ref_ceil_lat         (N, W)   refinement stage: ceiling boundary       (may be None)
    ref_depth_m          (N, W)   refinement stage: depth head             (may be None)

Files are ``.npz`` read with ``allow_pickle=False``: polygons are stored as their
concatenated vertices plus ``(N + 1,)`` offsets, ``meta`` as a JSON string.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from u2rle import geometry

__all__ = ["PredictionSet", "synthetic_prediction_set", "FORMAT_VERSION"]

FORMAT_VERSION = 1

_REQUIRED_COLUMNS = ("gt_floor_lat", "gt_ceil_lat", "gt_depth_m", "init_floor_lat", "init_sigma_lat")
_OPTIONAL_COLUMNS = ("init_ceil_lat", "init_depth_m", "ref_floor_lat", "ref_ceil_lat", "ref_depth_m")
_COLUMN_FIELDS = _REQUIRED_COLUMNS + _OPTIONAL_COLUMNS


@dataclass(eq=False)
class PredictionSet:
    """Per-column outputs of both stages for one split, with the ground truth (see module doc)."""

    names: np.ndarray
    width: int
    camera_height_m: np.ndarray
    ceiling_height_m: np.ndarray
    gt_floor_lat: np.ndarray
    gt_ceil_lat: np.ndarray
    gt_depth_m: np.ndarray
    valid: np.ndarray
    gt_polygons: list[np.ndarray]
    init_floor_lat: np.ndarray
    init_sigma_lat: np.ndarray
    init_ceil_lat: np.ndarray | None = None
    init_depth_m: np.ndarray | None = None
    ref_floor_lat: np.ndarray | None = None
    ref_ceil_lat: np.ndarray | None = None
    ref_depth_m: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.width = int(self.width)
        if self.width <= 0:
            raise ValueError(f"width must be positive, got {self.width}")
        self.names = np.asarray(self.names, dtype=str).reshape(-1)
        n = len(self.names)
        for name in ("camera_height_m", "ceiling_height_m"):
            arr = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if arr.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
            setattr(self, name, arr)
        for name in _COLUMN_FIELDS:
            value = getattr(self, name)
            if value is None:
                if name in _REQUIRED_COLUMNS:
                    raise ValueError(f"{name} is required")
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (n, self.width):
                raise ValueError(f"{name}: expected shape ({n}, {self.width}), got {arr.shape}")
            setattr(self, name, arr)
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (n, self.width):
            raise ValueError(f"valid: expected shape ({n}, {self.width}), got {valid.shape}")
        self.valid = valid
        if self.ref_floor_lat is None and (self.ref_ceil_lat is not None or self.ref_depth_m is not None):
            raise ValueError("refinement outputs given without ref_floor_lat")
        polys = [np.asarray(p, dtype=np.float64) for p in self.gt_polygons]
        if len(polys) != n:
            raise ValueError(f"gt_polygons: expected {n} polygons, got {len(polys)}")
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] != 2:
                raise ValueError(f"gt_polygons[{i}]: expected an (M, 2) array, got shape {p.shape}")
        self.gt_polygons = polys
        self.meta = dict(self.meta)

    # ----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.names)

    @property
    def has_refinement(self) -> bool:
        return self.ref_floor_lat is not None

    def __repr__(self) -> str:
        ref = "with refinement" if self.has_refinement else "initial stage only"
        return f"PredictionSet(N={len(self)}, W={self.width}, {ref})"

    @classmethod
    def from_samples(
        cls, samples: Sequence[Any], width: int, **predictions: np.ndarray | None
    ) -> PredictionSet:
        """Build a set from :class:`u2rle.data.LayoutSample` objects and stage outputs.

        The ground truth (per-column boundaries and depth by ray casting, heights,
        polygons, names) comes from the samples; ``predictions`` are the stage fields
        (``init_floor_lat=..., init_sigma_lat=..., ref_floor_lat=...``), each ``(N, W)``.
        ``valid`` marks the columns with a finite ground-truth depth.
        """
        unknown = set(predictions) - set(_COLUMN_FIELDS[3:]) - {"meta"}
        if unknown:
            raise TypeError(f"unknown prediction fields: {sorted(unknown)}")
        cols = [s.columns(width) for s in samples]
        gt_floor = np.stack([c[0] for c in cols]) if cols else np.zeros((0, width))
        gt_ceil = np.stack([c[1] for c in cols]) if cols else np.zeros((0, width))
        gt_depth = np.stack([c[2] for c in cols]) if cols else np.zeros((0, width))
        return cls(
            names=np.array([s.name for s in samples], dtype=str),
            width=width,
            camera_height_m=np.array([s.camera_height_m for s in samples], dtype=np.float64),
            ceiling_height_m=np.array([s.ceiling_height_m for s in samples], dtype=np.float64),
            gt_floor_lat=gt_floor,
            gt_ceil_lat=gt_ceil,
            gt_depth_m=gt_depth,
            valid=np.isfinite(gt_depth),
            gt_polygons=[np.asarray(s.polygon_m, dtype=np.float64) for s in samples],
            **predictions,  # type: ignore[arg-type]
        )

    # ----------------------------------------------------------------------------------
    def subset(self, indices: Sequence[int] | np.ndarray) -> PredictionSet:
        """A new set with the samples at ``indices`` (integer indices or a boolean mask)."""
        idx = np.asarray(indices)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64).reshape(-1)
        kwargs: dict[str, Any] = {
            name: (None if getattr(self, name) is None else getattr(self, name)[idx].copy())
            for name in _COLUMN_FIELDS
        }
        return PredictionSet(
            names=self.names[idx].copy(),
            width=self.width,
            camera_height_m=self.camera_height_m[idx].copy(),
            ceiling_height_m=self.ceiling_height_m[idx].copy(),
            valid=self.valid[idx].copy(),
            gt_polygons=[self.gt_polygons[i].copy() for i in idx],
            meta=dict(self.meta),
            **kwargs,
        )

    def _arrays(self) -> dict[str, np.ndarray]:
        polys = self.gt_polygons
        offsets = np.zeros(len(polys) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(p) for p in polys])
        verts = np.concatenate(polys) if polys else np.zeros((0, 2))
        out: dict[str, np.ndarray] = {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "width": np.array(self.width, dtype=np.int64),
            "names": self.names,
            "camera_height_m": self.camera_height_m,
            "ceiling_height_m": self.ceiling_height_m,
            "valid": self.valid,
            "gt_polygon_vertices": verts.reshape(-1, 2),
            "gt_polygon_offsets": offsets,
        }
        for name in _COLUMN_FIELDS:
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    @property
    def fingerprint(self) -> str:
        """SHA-256 (first 16 hex digits) of every array and the width; ``meta`` is left out.

        Computed on each access (about 0.2 s for 1000 panoramas at W = 1024).
        """
        h = hashlib.sha256()
        for key, arr in sorted(self._arrays().items()):
            if key == "format_version":
                continue
            a = np.ascontiguousarray(arr)
            h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:16]

    def save(self, path: str | Path, compress: bool = False) -> Path:
        """Write the set as ``.npz`` (no pickles); returns the path written."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self._arrays()
        arrays["meta_json"] = np.array(json.dumps(self.meta, sort_keys=True))
        with open(path, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> PredictionSet:
        """Read a set written by :meth:`save` (``allow_pickle=False``)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such prediction file")
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            version = int(z["format_version"]) if "format_version" in keys else -1
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: prediction file format {version}, expected {FORMAT_VERSION}")
            offsets = z["gt_polygon_offsets"]
            verts = z["gt_polygon_vertices"]
            polys = [verts[offsets[i] : offsets[i + 1]].copy() for i in range(len(offsets) - 1)]
            kwargs = {name: (z[name] if name in keys else None) for name in _COLUMN_FIELDS}
            meta = json.loads(str(z["meta_json"])) if "meta_json" in keys else {}
            return cls(
                names=z["names"],
                width=int(z["width"]),
                camera_height_m=z["camera_height_m"],
                ceiling_height_m=z["ceiling_height_m"],
                valid=z["valid"],
                gt_polygons=polys,
                meta=meta,
                **kwargs,
            )


# --------------------------------------------------------------------------------------
# A synthetic, realistic-looking set (benchmarks, tests, smoke modes)
# --------------------------------------------------------------------------------------
def _random_room(rng: np.random.Generator) -> np.ndarray:
    """A rectangle or an L-shaped room (metres, CCW) whose every wall the camera sees."""
    w, l = rng.uniform(2.5, 14.0, size=2)
    if rng.random() < 0.5:
        poly = np.array([[0, 0], [w, 0], [w, l], [0, l]], dtype=np.float64)
        cam_box = (0.3, w - 0.3, 0.3, l - 0.3)
    else:
        cw, cl = rng.uniform(0.25, 0.6) * w, rng.uniform(0.25, 0.6) * l
        poly = np.array(
            [[0, 0], [w, 0], [w, l - cl], [w - cw, l - cl], [w - cw, l], [0, l]], dtype=np.float64
        )
        # the camera stands where both arms overlap, so the whole L is visible (star-shaped)
        cam_box = (0.3, w - cw - 0.3, 0.3, l - cl - 0.3)
    cam = np.array([rng.uniform(cam_box[0], cam_box[1]), rng.uniform(cam_box[2], cam_box[3])])
    angle = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return (poly - cam) @ rot.T


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], width_cols: float) -> np.ndarray:
    """Unit-variance noise correlated over ``width_cols`` columns, circular along the last axis."""
    n, w = shape
    white = rng.standard_normal(shape)
    k = np.fft.rfftfreq(w) * w
    filt = np.exp(-0.5 * (k * width_cols / w * 2 * np.pi) ** 2)
    out = np.fft.irfft(np.fft.rfft(white, axis=1) * filt, n=w, axis=1)
    return out / np.maximum(out.std(axis=1, keepdims=True), 1e-12)


def synthetic_prediction_set(
    n: int = 100, width: int = 1024, seed: int = 0, refinement: bool = True
) -> PredictionSet:
    """A random but realistic :class:`PredictionSet` of ``n`` rooms (no network involved).

    Rooms are rectangles and L-shapes of 2.5-14 m sides; the initial stage's pixel error
    grows with the wall distance (0.6 px + 0.25 px/m) and its sigma tracks that error
    within a log-normal factor; the refinement stage is worse near (1.2 px) but grows
    slower (0.08 px/m), so it wins on distant walls, as in the paper's ablation.
    """
    rng = np.random.default_rng(seed)
    height = width // 2
    px = np.pi / height  # one pixel of latitude
    cam_h = rng.uniform(1.4, 1.7, size=n)
    ceil_h = rng.uniform(2.4, 3.2, size=n)
    polys = [_random_room(rng) for _ in range(n)]
    gt = [geometry.polygon_columns(p, width, cam_h[i], ceil_h[i]) for i, p in enumerate(polys)]
    gt_floor = np.stack([g[0] for g in gt]) if n else np.zeros((0, width))
    gt_ceil = np.stack([g[1] for g in gt]) if n else np.zeros((0, width))
    gt_depth = np.stack([g[2] for g in gt]) if n else np.zeros((0, width))

    def noisy(lat: np.ndarray, std_px: np.ndarray, sign: float) -> np.ndarray:
        noise = 0.7 * _smooth_noise(rng, lat.shape, 24.0) + 0.3 * rng.standard_normal(lat.shape)
        out = lat + noise * std_px * px
        # keep boundaries on their side of the horizon (a network's head does the same)
        return sign * np.maximum(sign * out, 0.5 * px)

    std_init = 0.6 + 0.25 * gt_depth
    init_floor = noisy(gt_floor, std_init, -1.0)
    init_sigma = std_init * px * np.exp(0.3 * rng.standard_normal(gt_depth.shape))
    init_ceil = noisy(gt_ceil, 0.5 + 0.1 * gt_depth, 1.0)
    init_depth = gt_depth * (1 + 0.04 * (1 + 0.05 * gt_depth) * _smooth_noise(rng, gt_depth.shape, 16.0))
    kwargs: dict[str, Any] = {}
    if refinement:
        std_ref = 1.2 + 0.08 * gt_depth
        kwargs = {
            "ref_floor_lat": noisy(gt_floor, std_ref, -1.0),
            "ref_ceil_lat": noisy(gt_ceil, 0.7 + 0.06 * gt_depth, 1.0),
            "ref_depth_m": gt_depth * (1 + 0.03 * _smooth_noise(rng, gt_depth.shape, 16.0)),
        }
    return PredictionSet(
        names=np.array([f"synthetic_{seed}_{i:05d}" for i in range(n)]),
        width=width,
        camera_height_m=cam_h,
        ceiling_height_m=ceil_h,
        gt_floor_lat=gt_floor,
        gt_ceil_lat=gt_ceil,
        gt_depth_m=gt_depth,
        valid=np.isfinite(gt_depth),
        gt_polygons=polys,
        init_floor_lat=init_floor,
        init_sigma_lat=init_sigma,
        init_ceil_lat=init_ceil,
        init_depth_m=init_depth,
        meta={"source": "synthetic_prediction_set", "n": n, "width": width, "seed": seed},
        **kwargs,
    )
