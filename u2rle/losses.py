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


def refine_loss(
    pred: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    lam: float = 10.0,
    nu: float = 5.0,
    distance_aware: bool = True,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Refinement-stage loss: ``sum |y^ - y| d + nu sum |d^ - d| + lam L1_corner + L1_ceil`` (eq. 9).

    Args:
        pred, target: see the module docstring.
        lam: weight of the corner term (paper: 10).
        nu: weight of the depth term (paper: 5).
        distance_aware: weight the floor L1 by the ground-truth depth d (metres, eq. 8).
            False gives the plain L1 floor term (the ablation); the depth term keeps its
            weight nu (pass ``nu=1.0`` as well for a fully HorizonNet-like loss).

    Returns:
        ``(total, parts)``: the scalar loss, and the unweighted terms ``floor`` (depth-weighted
        when ``distance_aware``), ``ceil``, ``depth``, ``corner`` (detached, for logging).
    """
    valid = _valid_mask(target, _get(target, "floor", "target"))
    if distance_aware:
        y_hat, y = _pair(pred, target, "floor", valid)
        _, d = _pair(pred, target, "depth", valid)
        floor = _reduce((y_hat - y).abs() * d.clamp(min=0.0), valid)
    else:
        floor = _l1(pred, target, "floor", valid)
    parts = {"floor": floor, **_l1_terms(pred, target, valid)}
    total = parts["floor"] + nu * parts["depth"] + lam * parts["corner"] + parts["ceil"]
    return total, {k: v.detach() for k, v in parts.items()}
