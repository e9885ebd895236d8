"""Is the floor boundary's sigma right? Coverage of its nominal intervals on validation, and a fix.

    from u2rle.calibration import calibrate
    cal = calibrate(val_predictions, policy, rooms="zind sample, split=train (real)")
    cal.coverage_raw           # {"68": 0.57, "95": 0.83}: share of columns within 1 / 2 sigma
    cal.scale                  # sigma x scale covers 68.3 % of the validation columns
    cal.scale_for(median_depth_m=3.1)   # (scale, profile) for one prediction

The initial stage's sigma is a Gaussian standard deviation of the floor boundary's
latitude. If it is right, 68.3 % of the columns' true boundaries lie within 1 sigma of
the prediction and 95.4 % within 2 sigma. :func:`coverage` measures those shares on
validation predictions (:class:`u2rle.predictions.PredictionSet`); :func:`fit_scale` is the
factor on sigma that makes the 1-sigma interval cover 68.3 % of the columns (the
68.27 % quantile of ``|error| / sigma``: robust to the heavy tail of gross errors, which a
mean of squares would let dominate). The error is that of the floor boundary the floor
plan is made from: the merged one when a policy with a refinement stage is given.

**Profiles.** Coverage depends on the rooms (small rooms, large rooms, real or synthetic
textures). A panorama belongs to a size profile by the median depth of its predicted
floor boundary (known at prediction time): ``small`` below :data:`PROFILE_EDGE_M`, ``large``
above. A profile gets its own scale when it has at least :data:`MIN_PROFILE_PANOS` panoramas
and its scale differs from the overall one by more than :data:`PROFILE_DIFF`; otherwise
the overall scale is used. ``rooms`` says which rooms the calibration was measured on: it
holds for rooms like those.

**Walls and area.** With floor plans (``walls=True``) the same validation panoramas also
check the propagated ± (:mod:`u2rle.uncertainty`) where it is read: the share of walls
whose ground-truth distance (the ground-truth floor points of the wall's columns, along
the wall's normal) lies within 1 / 2 sigma of the plan's, and the share of rooms whose
annotated visible area lies within the area interval, raw and with the scale.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from u2rle import geometry
from u2rle.metrics import MAX_DEPTH_M, MIN_DEPTH_M

if TYPE_CHECKING:  # pragma: no cover
    from u2rle.merge import MergePolicy
    from u2rle.predictions import PredictionSet

__all__ = ["NOMINAL", "PROFILE_EDGE_M", "Calibration", "coverage", "coverage_curve", "fit_scale",
           "median_depth_m", "merged_floor", "calibrate", "load_calibration"]

NOMINAL = {"68": (1.0, 0.6827), "95": (2.0, 0.9545)}  # name: (half-width in sigmas, Gaussian coverage)
PROFILE_EDGE_M = 2.5  # median predicted floor depth (metres) between the small and large room profiles
MIN_PROFILE_PANOS = 3  # a profile needs this many validation panoramas to get its own scale
PROFILE_DIFF = 0.15  # ... and a scale this much (relative) away from the overall one
WALL_STRAIGHT_M = 0.05  # ground-truth points of a wall's columns within this of their line: one wall
MIN_WALL_COLUMNS = 3


def coverage(errors: np.ndarray, sigma: np.ndarray, k: float | np.ndarray = 1.0) -> np.ndarray | float:
    """Share of ``|errors| <= k * sigma`` over the finite entries (``nan`` when there are none).

    ``k`` may be an array of half-widths (in sigmas); the result then has its shape.
    """
    e, s = np.abs(np.asarray(errors, np.float64)).ravel(), np.asarray(sigma, np.float64).ravel()
    ok = np.isfinite(e) & np.isfinite(s)
    ks = np.atleast_1d(np.asarray(k, np.float64))
    if not ok.any():
        out = np.full(ks.shape, math.nan)
    else:
        out = (e[ok][None] <= ks[:, None] * s[ok][None]).mean(1)
    return float(out[0]) if np.ndim(k) == 0 else out


def coverage_curve(errors: np.ndarray, sigma: np.ndarray, ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(nominal, observed)`` coverage at half-widths ``ks`` (sigmas): nominal ``erf(k / sqrt 2)``."""
    ks = np.asarray(ks, np.float64)
    nominal = np.array([math.erf(k / math.sqrt(2)) for k in ks])
    return nominal, np.atleast_1d(coverage(errors, sigma, ks))


def fit_scale(errors: np.ndarray, sigma: np.ndarray, target: float = NOMINAL["68"][1]) -> float:
    """The factor on ``sigma`` whose 1-sigma interval covers ``target`` of the finite entries.

    The ``target`` quantile of ``|error| / sigma`` (``1.0`` when nothing is finite; a zero
    sigma with a non-zero error counts as an infinitely large ratio).
    """
    e, s = np.abs(np.asarray(errors, np.float64)).ravel(), np.abs(np.asarray(sigma, np.float64)).ravel()
    ok = np.isfinite(e) & np.isfinite(s)
    if not ok.any():
        return 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(s[ok] > 0, e[ok] / np.where(s[ok] > 0, s[ok], 1.0), np.where(e[ok] > 0, np.inf, 0.0))
    return float(np.quantile(ratio, target, method="higher"))


def median_depth_m(floor_lat: np.ndarray, camera_height_m: float) -> float:
    """Median floor depth of a per-column boundary ``(W,)`` (clipped as the floor plan's), metres."""
    d = geometry.floor_lat_to_depth(np.asarray(floor_lat, np.float64), camera_height_m)
    return float(np.median(np.where(np.isfinite(d), np.clip(d, MIN_DEPTH_M, MAX_DEPTH_M), MAX_DEPTH_M)))


def _cov_dict(errors: np.ndarray, sigma: np.ndarray) -> dict[str, float]:
    return {name: round(float(coverage(errors, sigma, k)), 4) for name, (k, _) in NOMINAL.items()}


@dataclass
class Calibration:
    """A recalibration of the floor boundary's sigma, measured on validation predictions.

    Attributes:
        scale: factor on sigma (overall).
        coverage_raw / coverage_calibrated: ``{"68": share within 1 sigma, "95": within 2}``
            of the validation columns, with sigma and with ``scale * sigma``.
        n_columns / n_panos: what they were measured on.
        rooms: which rooms (data spec, split, real or synthetic): the ± holds for rooms like them.
        profiles: ``{name: {"scale", "used", "n_panos", "n_columns", "coverage_raw",
            "coverage_calibrated", "median_depth_m": [lo, hi]}}`` (see the module docstring).
        profile_edge_m: the median depth between the ``small`` and ``large`` profiles.
        walls / area: coverage of the propagated wall-distance and area intervals on the same
            panoramas (``{"n", "raw": {...}, "calibrated": {...}}``), empty without floor plans.
    """

    scale: float = 1.0
    coverage_raw: dict[str, float] = field(default_factory=dict)
    coverage_calibrated: dict[str, float] = field(default_factory=dict)
    n_columns: int = 0
    n_panos: int = 0
    rooms: str = ""
    profiles: dict[str, dict[str, Any]] = field(default_factory=dict)
    profile_edge_m: float = PROFILE_EDGE_M
    walls: dict[str, Any] = field(default_factory=dict)
    area: dict[str, Any] = field(default_factory=dict)

    def profile_of(self, median_depth: float) -> str:
        return "small" if median_depth < self.profile_edge_m else "large"

    def scale_for(self, median_depth: float | None = None) -> tuple[float, str]:
        """``(scale, profile)`` for a prediction whose floor's median depth is ``median_depth`` m."""
        if median_depth is not None and math.isfinite(median_depth):
            name = self.profile_of(median_depth)
            prof = self.profiles.get(name)
            if prof and prof.get("used"):
                return float(prof["scale"]), name
        return float(self.scale), "all"

    def summary(self, profile: str = "all") -> dict[str, Any]:
        """The short record written with each prediction."""
        prof = self.profiles.get(profile, {}) if profile != "all" else {}
        return {"rooms": self.rooms, "n_panos": prof.get("n_panos", self.n_panos),
                "coverage_raw": prof.get("coverage_raw", self.coverage_raw),
                "coverage_calibrated": prof.get("coverage_calibrated", self.coverage_calibrated),
                "walls": self.walls.get("calibrated", {}), "nominal": {k: v[1] for k, v in NOMINAL.items()}}

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown calibration keys {sorted(unknown)}")
        cal = cls(**data)
        if not (isinstance(cal.scale, (int, float)) and cal.scale >= 0 and math.isfinite(cal.scale)):
            raise ValueError(f"calibration scale must be a finite number >= 0, got {cal.scale!r}")
        return cal


def load_calibration(path: str | Path | None) -> Calibration | None:
    """A :class:`Calibration` from JSON: a calibration dict, or any file with a ``"calibration"``
    key (a policy file, a trial's ``result.json``, a model's ``u2rle_model.json``); ``None``
    when ``path`` is ``None`` or the file has none."""
    if path is None:
        return None
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read calibration, expected JSON ({exc})") from exc
    if isinstance(data, dict) and "calibration" in data:
        data = data["calibration"]
    elif not (isinstance(data, dict) and "scale" in data and "coverage_raw" in data):
        return None
    if data is None:
        return None
    try:
        return Calibration.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a calibration ({exc})") from exc


# --------------------------------------------------------------------------------------
# Measuring it on validation predictions
# --------------------------------------------------------------------------------------
def merged_floor(pset: PredictionSet, policy: MergePolicy | None) -> np.ndarray:
    """``(N, W)`` the floor boundary the floor plans are made from."""
    if policy is None or pset.ref_floor_lat is None or policy.mode == "initial":
        return np.asarray(pset.init_floor_lat, np.float64)
    floor, _ = policy.apply(pset.init_floor_lat, pset.ref_floor_lat, pset.init_sigma_lat, pset.camera_height_m)
    return np.asarray(floor, np.float64)


def _wall_and_area_errors(pset: PredictionSet, floor: np.ndarray,
                          max_panos: int | None = None) -> tuple[list, list, list, list]:
    """Per validation wall ``(error, raw sigma)`` of its distance and per room of its area (metres)."""
    from u2rle.floorplan import floor_plan
    from u2rle.uncertainty import edge_columns, edge_lines

    rays = geometry.lon_to_dir(geometry.column_lons(pset.width))
    we, ws, ae, asg = [], [], [], []
    for i in range(len(pset) if max_panos is None else min(len(pset), max_panos)):
        h = float(pset.camera_height_m[i])
        sig = pset.init_sigma_lat[i]
        try:
            plan = floor_plan(floor[i], h, sigma=sig)
        except ValueError:
            continue
        unc = plan.uncertainty
        _, n, _, _ = edge_lines(plan.vertices_m)
        gt_pts = np.asarray(pset.gt_depth_m[i], np.float64)[:, None] * rays
        for j, idx in enumerate(edge_columns(plan.vertex_columns, pset.width)):
            idx = idx[np.asarray(pset.valid[i])[idx] & np.isfinite(pset.gt_depth_m[i][idx])]
            if plan.edge_kinds[j] != "wall" or len(idx) < MIN_WALL_COLUMNS:
                continue
            off = gt_pts[idx] @ n[j]
            if np.ptp(off) > WALL_STRAIGHT_M + 0.02 * float(np.median(off)):
                continue  # the ground truth turns a corner within this wall's columns: no one distance
            we.append(float(unc.distance_m[j] - np.median(off)))
            ws.append(float(unc.distance_sigma_m[j]))
        if i < len(pset.gt_polygons) and len(pset.gt_polygons[i]) >= 3:
            ae.append(float(unc.area_m2 - abs(geometry.polygon_area(pset.gt_polygons[i]))))
            asg.append(float(unc.area_sigma_m2))
    return we, ws, ae, asg


def calibrate(pset: PredictionSet, policy: MergePolicy | None = None, rooms: str = "",
              walls: bool = True, profile_edge_m: float = PROFILE_EDGE_M,
              max_wall_panos: int | None = None) -> Calibration:
    """The :class:`Calibration` of ``pset``'s initial-stage sigma (see the module docstring).

    Args:
        pset: validation predictions with ground truth (never the test split).
        policy: the merge policy the model uses (``None``: the initial stage's floor).
        rooms: a description of the rooms, recorded (e.g. ``"zind sample, split=train (real)"``).
        walls: also check the wall-distance and area intervals (one floor plan per panorama).
        max_wall_panos: check them on the first this many panoramas only (a floor plan costs
            tens of ms); ``None``: all.
        profile_edge_m: median depth between the ``small`` and ``large`` profiles (metres).
    """
    floor = merged_floor(pset, policy)
    err = floor - np.asarray(pset.gt_floor_lat, np.float64)  # (N, W)
    sig = np.asarray(pset.init_sigma_lat, np.float64)
    ok = np.asarray(pset.valid, bool) & np.isfinite(err) & np.isfinite(sig)
    scale = fit_scale(err[ok], sig[ok])
    cal = Calibration(scale=round(scale, 4), coverage_raw=_cov_dict(err[ok], sig[ok]),
                      coverage_calibrated=_cov_dict(err[ok], scale * sig[ok]), n_columns=int(ok.sum()),
                      n_panos=len(pset), rooms=rooms, profile_edge_m=float(profile_edge_m))
    med = np.array([median_depth_m(floor[i], float(pset.camera_height_m[i])) for i in range(len(pset))])
    for name, sel, rng in (("small", med < profile_edge_m, [0.0, profile_edge_m]),
                           ("large", med >= profile_edge_m, [profile_edge_m, None])):
        m = ok & sel[:, None]
        if not m.any():
            continue
        s = fit_scale(err[m], sig[m])
        used = int(sel.sum()) >= MIN_PROFILE_PANOS and abs(s / max(scale, 1e-12) - 1.0) > PROFILE_DIFF
        cal.profiles[name] = {"scale": round(s, 4), "used": bool(used), "n_panos": int(sel.sum()),
                              "n_columns": int(m.sum()), "median_depth_m": rng,
                              "coverage_raw": _cov_dict(err[m], sig[m]),
                              "coverage_calibrated": _cov_dict(err[m], (s if used else scale) * sig[m])}
    if walls:
        we, ws, ae, asg = _wall_and_area_errors(pset, floor, max_wall_panos)
        for key, e, s in (("walls", we, ws), ("area", ae, asg)):
            e, s = np.asarray(e), np.asarray(s)
            setattr(cal, key, {"n": len(e), "raw": _cov_dict(e, s), "calibrated": _cov_dict(e, scale * s)}
                    if len(e) else {})
    return cal
