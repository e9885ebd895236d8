"""U2RLE training losses (paper eqs. 1, 4, 7-9), for the initial and the refinement stage.

Inputs are dicts of ``(B, W)`` tensors, one value per image column:

* ``pred`` (the network's output): ``floor``, ``ceil`` (latitudes, radians), ``depth``
  (metres), ``corner`` (in [0, 1]) and, for the initial stage, ``sigma`` (radians, > 0).
* ``target``: ``floor``, ``ceil``, ``depth``, ``corner`` and ``valid`` (bool or 0/1 float;
  the columns that have ground truth; optional, default all columns).

Reduction. The paper sums every term over the W columns. Here each term is
``sum over valid columns / W`` per sample, then the mean over the batch: a constant
factor 1/W against the paper, which keeps the loss scale (and so the learning rate)
independent of the image resolution and leaves the ratios between terms (lambda, nu)
exactly the paper's. A sample with no valid column contributes 0.

Refinement-stage floor terms (``floor_weight``), per valid column i, ``h`` the camera
height (metres), ``d_i`` the ground-truth horizontal wall distance (metres), ``y`` the floor
latitude (radians):

* ``"depth"`` (the paper, eq. 8): ``|y^_i - y_i| * d_i``.
* ``"depth2"`` (ours): ``|y^_i - y_i| * (d_i^2 + h^2) / h``. The weight is ``|dd/dy|`` of
  ``d = h / tan(-y)``, the depth error one radian of latitude makes at distance ``d``, so
  the term is the first-order depth error in metres: near walls no longer dominate per
  metre of depth error (the paper's weight grows like ``d``, the error like ``d^2``).
* ``"metric"`` (ours): ``rho(D(y^_i) - min(d_i, D_max))``, the floor boundary projected to
  depth, ``D(y) = h / tan(-y)`` clipped at ``D_max = floor_max_depth`` (default 20 m, continued
  linearly past it so that a boundary at or above the horizon still gets a gradient, see
  :func:`floor_lat_to_depth_clipped`), and ``rho`` the Huber penalty with threshold
  ``floor_delta`` (default 0.5 m; ``rho(e) = e^2 / (2 delta)`` for ``|e| < delta``, else
  ``|e| - delta / 2``). Its gradient per column is bounded by ``|dD/dy|``.

``distance_aware=False`` is the paper's ablation "without distance-aware loss": plain L1
floor + ``lam`` corner + ceiling, no depth term; ``distance_aware=True, nu=0`` is
"depth-weighted floor only".

Numerics. Everything is computed in float32, also when ``pred`` comes from bf16
autocast. Invalid columns are replaced before any arithmetic, so NaN / inf garbage there
cannot leak into the loss or its gradient; sigma is clamped at :data:`SIGMA_EPS` and the
floor residual of the NLL at :data:`NLL_MAX_RESIDUAL`, so every finite input gives a
finite loss and finite gradients.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

# Lower clamp of sigma inside the NLL (radians). Below the model's own sigma_min (1e-3),
# so it only guards hand-made or foreign inputs; the gradient wrt sigma is 0 below it.
SIGMA_EPS = 1e-4
# Clamp of |y - mu| inside the NLL (radians). Latitude differences never exceed pi; the
# clamp only keeps (y - mu)^2 / sigma^2 finite in float32 for absurd inputs.
NLL_MAX_RESIDUAL = 1e3

FLOOR_LOSSES = ("nll", "l1")
# refinement-stage floor terms (module docstring): the paper's, then ours
FLOOR_WEIGHTS = ("depth", "depth2", "metric")
DEFAULT_FLOOR_MAX_DEPTH_M = 20.0  # "metric": depths clipped here
DEFAULT_FLOOR_DELTA_M = 0.5  # "metric": Huber threshold


def _get(d: Mapping[str, torch.Tensor], key: str, which: str) -> torch.Tensor:
    if key not in d:
        raise KeyError(f"{which} has no {key!r} entry (has {sorted(d)})")
    return d[key].float()


def _valid_mask(target: Mapping[str, torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """``(B, W)`` bool mask of the columns with ground truth."""
    valid = target.get("valid")
    if valid is None:
        return torch.ones_like(like, dtype=torch.bool)
    if valid.shape != like.shape:
        raise ValueError(f"target['valid'] has shape {tuple(valid.shape)}, expected {tuple(like.shape)}")
    return valid if valid.dtype == torch.bool else valid > 0.5


def _pair(
    pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], key: str, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 ``(B, W)`` prediction and target, the target zeroed outside ``valid``."""
    p, t = _get(pred, key, "pred"), _get(target, key, "target")
    if p.shape != t.shape or p.dim() != 2:
        raise ValueError(f"{key}: pred {tuple(p.shape)} and target {tuple(t.shape)} must both be (B, W)")
    return p, torch.where(valid, t, torch.zeros_like(t))


def _reduce(per_column: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(B, W)`` per-column loss -> scalar: sum over valid columns / W, mean over the batch."""
    per_column = torch.where(valid, per_column, torch.zeros_like(per_column))
    return (per_column.sum(dim=1) / per_column.shape[1]).mean()


def _l1(pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], key: str, valid: torch.Tensor):
    p, t = _pair(pred, target, key, valid)
    return _reduce((p - t).abs(), valid)


def _l1_terms(pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], valid: torch.Tensor
              ) -> dict[str, torch.Tensor]:
    """The L1 terms both stages share: ceiling boundary, depth and corner."""
    return {key: _l1(pred, target, key, valid) for key in ("ceil", "depth", "corner")}


def gaussian_nll(mu: torch.Tensor, sigma: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-column ``log sigma + (y - mu)^2 / (2 sigma^2)`` (eq. 1 without log sqrt(2 pi)).

    Shapes: all ``(B, W)``, returns ``(B, W)``. sigma is clamped at :data:`SIGMA_EPS` and
    ``|y - mu|`` at :data:`NLL_MAX_RESIDUAL`.
    """
    sigma = sigma.clamp(min=SIGMA_EPS)
    r = (y - mu).clamp(-NLL_MAX_RESIDUAL, NLL_MAX_RESIDUAL)
    return torch.log(sigma) + 0.5 * (r / sigma) ** 2


def initial_loss(
    pred: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    lam: float = 10.0,
    floor_loss: str = "nll",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Initial-stage loss: ``NLL_floor + L1_ceil + L1_depth + lam * L1_corner`` (eq. 4).

    Args:
        pred, target: see the module docstring (``pred`` needs ``sigma`` for "nll").
        lam: weight of the corner term (paper: 10).
        floor_loss: "nll" (the paper) or "l1" (the "without uncertainty" ablation:
            plain L1 on the floor latitude, sigma unused).

    Returns:
        ``(total, parts)``: the scalar loss, and the unweighted terms ``floor``, ``ceil``,
        ``depth``, ``corner`` (detached, for logging).
    """
    if floor_loss not in FLOOR_LOSSES:
        raise ValueError(f"floor_loss must be one of {FLOOR_LOSSES}, got {floor_loss!r}")
    valid = _valid_mask(target, _get(target, "floor", "target"))
    if floor_loss == "nll":
        mu, y = _pair(pred, target, "floor", valid)
        floor = _reduce(gaussian_nll(mu, _get(pred, "sigma", "pred"), y), valid)
    else:
        floor = _l1(pred, target, "floor", valid)
    parts = {"floor": floor, **_l1_terms(pred, target, valid)}
    total = parts["floor"] + parts["ceil"] + parts["depth"] + lam * parts["corner"]
    return total, {k: v.detach() for k, v in parts.items()}


def _camera_height(target: Mapping[str, torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """``(B, 1)`` float32 camera height (metres) from ``target["camera_height"]`` (``(B,)`` or ``()``)."""
    if "camera_height" not in target:
        raise KeyError(f"target has no 'camera_height' entry (has {sorted(target)}); "
                       "floor_weight 'depth2' and 'metric' need the camera height in metres")
    h = target["camera_height"].float().reshape(-1, 1)
    if h.shape[0] not in (1, like.shape[0]):
        raise ValueError(f"target['camera_height'] has {h.shape[0]} entries for a batch of {like.shape[0]}")
    if not bool(torch.all(h > 0)):
        raise ValueError("target['camera_height'] must be positive (metres)")
    return h.expand(like.shape[0], 1)


def floor_lat_to_depth_clipped(lat: torch.Tensor, h: torch.Tensor, max_depth: float) -> torch.Tensor:
    """Floor latitude -> horizontal depth ``h / tan(-lat)``, clipped at ``max_depth``, differentiable.

    Shapes: ``lat`` ``(B, W)`` (radians, negative below the horizon), ``h`` ``(B, 1)``
    (metres). Below ``lat_min = -atan(h / max_depth)`` (a nearer wall) this is the exact
    projection; at or above it (a wall at or beyond ``max_depth``, the horizon or above)
    it continues linearly with the slope at ``lat_min``, so a prediction beyond the clip
    still gets a finite gradient pointing back towards the floor (no dead zone, no inf).
    """
    a_min = torch.atan(h / max_depth)  # (B, 1) smallest depression angle, radians
    a = -lat
    a_c = torch.maximum(a, a_min)
    d = h / torch.tan(a_c)
    slope = (h / torch.sin(a_min) ** 2)  # |d d / d a| at a_min
    return torch.where(a >= a_min, d, max_depth + slope * (a_min - a))


def _robust(err: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber-like penalty of an error in metres: ``e^2 / (2 delta)`` below ``delta``, ``|e| - delta/2`` above.

    Its gradient is bounded by 1 (per metre); ``delta = 0`` is plain L1.
    """
    a = err.abs()
    if delta <= 0:
        return a
    return torch.where(a < delta, 0.5 * a * a / delta, a - 0.5 * delta)


def refine_loss(
    pred: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    lam: float = 10.0,
    nu: float = 5.0,
    distance_aware: bool = True,
    floor_weight: str = "depth",
    floor_max_depth: float = DEFAULT_FLOOR_MAX_DEPTH_M,
    floor_delta: float = DEFAULT_FLOOR_DELTA_M,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Refinement-stage loss (eq. 9 and the variants of the module docstring).

    ``distance_aware=True``: ``L = L_floor + nu L1_depth + lam L1_corner + L1_ceil`` with
    ``L_floor`` chosen by ``floor_weight`` (``"depth"``: the paper's ``|y^ - y| d``;
    ``"depth2"`` and ``"metric"``: ours). ``distance_aware=False`` (the paper's ablation
    "without distance-aware loss"): ``L = L1_floor + lam L1_corner + L1_ceil`` with no depth
    term (``nu`` and ``floor_weight`` unused). "Depth-weighted floor only" is
    ``distance_aware=True, nu=0``.

    Args:
        pred, target: see the module docstring; ``"depth2"`` and ``"metric"`` also need
            ``target["camera_height"]`` (``(B,)``, metres).
        lam: weight of the corner term (paper: 10).
        nu: weight of the depth-head term (paper: 5).
        distance_aware: the paper's distance-aware loss (eqs. 7 and 8), or plain L1.
        floor_weight: one of :data:`FLOOR_WEIGHTS`.
        floor_max_depth: ``"metric"``: depths clipped here (metres).
        floor_delta: ``"metric"``: Huber threshold (metres; 0 = L1).

    Returns:
        ``(total, parts)``: the scalar loss, and the unweighted terms ``floor`` (as used in
        the total), ``ceil``, ``depth``, ``corner`` (detached, for logging).
    """
    if floor_weight not in FLOOR_WEIGHTS:
        raise ValueError(f"floor_weight must be one of {FLOOR_WEIGHTS}, got {floor_weight!r}")
    if not floor_max_depth > 0 or floor_delta < 0:
        raise ValueError(f"floor_max_depth must be > 0 and floor_delta >= 0, got {floor_max_depth}, {floor_delta}")
    valid = _valid_mask(target, _get(target, "floor", "target"))
    if not distance_aware:
        floor = _l1(pred, target, "floor", valid)
    else:
        y_hat, y = _pair(pred, target, "floor", valid)
        _, d = _pair(pred, target, "depth", valid)
        d = d.clamp(min=0.0)
        if floor_weight == "depth":
            per_col = (y_hat - y).abs() * d
        elif floor_weight == "depth2":
            h = _camera_height(target, y)
            per_col = (y_hat - y).abs() * (d * d + h * h) / h
        else:  # metric
            h = _camera_height(target, y)
            d_hat = floor_lat_to_depth_clipped(y_hat, h, floor_max_depth)
            per_col = _robust(d_hat - d.clamp(max=floor_max_depth), floor_delta)
        floor = _reduce(per_col, valid)
    parts = {"floor": floor, **_l1_terms(pred, target, valid)}
    depth_weight = nu if distance_aware else 0.0
    total = parts["floor"] + depth_weight * parts["depth"] + lam * parts["corner"] + parts["ceil"]
    return total, {k: v.detach() for k, v in parts.items()}
