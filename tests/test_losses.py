"""Tests for u2rle.losses: hand-computed values, reduction, masking, numerics, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from u2rle.losses import SIGMA_EPS, gaussian_nll, initial_loss, refine_loss


def _tiny() -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """B = 1, W = 4; column 2 has no ground truth."""
    pred = {
        "floor": torch.tensor([[-0.5, -0.5, -0.4, -0.3]]),
        "sigma": torch.tensor([[0.1, 0.2, 0.1, 0.5]]),
        "ceil": torch.tensor([[0.5, 0.4, 0.3, 0.2]]),
        "depth": torch.tensor([[2.0, 3.0, 4.0, 5.0]]),
        "corner": torch.tensor([[0.0, 0.5, 1.0, 0.25]]),
    }
    target = {
        "floor": torch.tensor([[-0.6, -0.5, -0.4, -0.1]]),
        "ceil": torch.tensor([[0.5, 0.5, 0.5, 0.5]]),
        "depth": torch.tensor([[1.0, 3.0, 9.0, 7.0]]),
        "corner": torch.tensor([[0.0, 1.0, 1.0, 0.0]]),
        "valid": torch.tensor([[True, True, False, True]]),
    }
    return pred, target


# Per-column terms of _tiny() over the valid columns 0, 1, 3 (W = 4):
NLL_COLS = [
    math.log(0.1) + 0.1**2 / (2 * 0.1**2),
    math.log(0.2),
    math.log(0.5) + 0.2**2 / (2 * 0.5**2),
]
L1_FLOOR = (0.1 + 0.0 + 0.2) / 4
L1_CEIL = (0.0 + 0.1 + 0.3) / 4
L1_DEPTH = (1.0 + 0.0 + 2.0) / 4
L1_CORNER = (0.0 + 0.5 + 0.25) / 4
WEIGHTED_FLOOR = (0.1 * 1.0 + 0.0 * 3.0 + 0.2 * 7.0) / 4


def test_initial_loss_hand_computed() -> None:
    pred, target = _tiny()
    total, parts = initial_loss(pred, target, lam=10.0)
    assert parts["floor"].item() == pytest.approx(sum(NLL_COLS) / 4, rel=1e-5)
    assert parts["ceil"].item() == pytest.approx(L1_CEIL, rel=1e-5)
    assert parts["depth"].item() == pytest.approx(L1_DEPTH, rel=1e-5)
    assert parts["corner"].item() == pytest.approx(L1_CORNER, rel=1e-5)
    expected = sum(NLL_COLS) / 4 + L1_CEIL + L1_DEPTH + 10.0 * L1_CORNER
    assert total.item() == pytest.approx(expected, rel=1e-5)


def test_initial_loss_l1_ablation_ignores_sigma() -> None:
    pred, target = _tiny()
    total, parts = initial_loss(pred, target, lam=2.0, floor_loss="l1")
    assert parts["floor"].item() == pytest.approx(L1_FLOOR, rel=1e-5)
    assert total.item() == pytest.approx(L1_FLOOR + L1_CEIL + L1_DEPTH + 2.0 * L1_CORNER, rel=1e-5)
    del pred["sigma"]
    total2, _ = initial_loss(pred, target, lam=2.0, floor_loss="l1")
    assert total2.item() == pytest.approx(total.item())


def test_refine_loss_hand_computed() -> None:
    pred, target = _tiny()
    total, parts = refine_loss(pred, target, lam=10.0, nu=5.0)
    assert parts["floor"].item() == pytest.approx(WEIGHTED_FLOOR, rel=1e-5)
    expected = WEIGHTED_FLOOR + 5.0 * L1_DEPTH + 10.0 * L1_CORNER + L1_CEIL
    assert total.item() == pytest.approx(expected, rel=1e-5)
    total, parts = refine_loss(pred, target, lam=10.0, nu=5.0, distance_aware=False)
    assert parts["floor"].item() == pytest.approx(L1_FLOOR, rel=1e-5)
    assert total.item() == pytest.approx(L1_FLOOR + 10.0 * L1_CORNER + L1_CEIL, rel=1e-5)  # no nu L_depth


def test_reduction_is_sum_over_valid_over_w_then_batch_mean() -> None:
    pred, target = _tiny()
    # Sample 2: same prediction, no valid column -> contributes 0 to the batch mean.
    pred2 = {k: torch.cat([v, v]) for k, v in pred.items()}
    target2 = {k: torch.cat([v, v]) for k, v in target.items()}
    target2["valid"][1] = False
    total1, _ = refine_loss(pred, target)
    total2, _ = refine_loss(pred2, target2)
    assert total2.item() == pytest.approx(total1.item() / 2, rel=1e-6)
    # A 0/1 float mask behaves as the bool mask; no mask means every column.
    target_f = dict(target, valid=target["valid"].float())
    assert refine_loss(pred, target_f)[0].item() == pytest.approx(total1.item())
    target_all = {k: v for k, v in target.items() if k != "valid"}
    target_ones = dict(target, valid=torch.ones(1, 4, dtype=torch.bool))
    assert refine_loss(pred, target_all)[0].item() == pytest.approx(refine_loss(pred, target_ones)[0].item())


def test_invalid_columns_do_not_leak_nan() -> None:
    pred, target = _tiny()
    for k in ("floor", "ceil", "depth", "corner"):
        target[k][0, 2] = float("nan")
    p = {k: v.clone().requires_grad_(True) for k, v in pred.items()}
    for fn in (initial_loss, refine_loss):
        total, _ = fn(p, target)
        total.backward()
        assert torch.isfinite(total)
        assert all(torch.isfinite(v.grad).all() for v in p.values() if v.grad is not None)
    assert initial_loss(pred, target)[0].item() == pytest.approx(initial_loss(*_tiny())[0].item())


@pytest.mark.parametrize("sigma_value", [0.0, -1.0, 1e-12, SIGMA_EPS, 1e6])
@pytest.mark.parametrize("error", [0.0, 1.0, 1e6])
def test_numerically_safe(sigma_value: float, error: float) -> None:
    b, w = 2, 8
    pred = {
        "floor": torch.full((b, w), -0.5, requires_grad=True),
        "sigma": torch.full((b, w), sigma_value, requires_grad=True),
        "ceil": torch.full((b, w), 0.5, requires_grad=True),
        "depth": torch.full((b, w), 2.0, requires_grad=True),
        "corner": torch.full((b, w), 0.5, requires_grad=True),
    }
    target = {
        "floor": torch.full((b, w), -0.5 + error),
        "ceil": torch.full((b, w), 0.5 - error),
        "depth": torch.full((b, w), 2.0 + error),
        "corner": torch.full((b, w), error),
        "valid": torch.ones(b, w, dtype=torch.bool),
    }
    target["valid"][1] = False  # a sample without ground truth
    for fn in (initial_loss, refine_loss):
        for v in pred.values():
            v.grad = None
        total, parts = fn(pred, target)
        total.backward()
        assert torch.isfinite(total), (fn.__name__, total)
        assert all(torch.isfinite(t) for t in parts.values())
        for name, v in pred.items():
            if fn is refine_loss and name == "sigma":  # the refinement stage has no sigma head
                continue
            assert v.grad is not None and torch.isfinite(v.grad).all(), (fn.__name__, name)


def test_all_invalid_gives_zero_loss() -> None:
    pred, target = _tiny()
    target["valid"] = torch.zeros(1, 4, dtype=torch.bool)
    assert initial_loss(pred, target, floor_loss="l1")[0].item() == 0.0
    assert refine_loss(pred, target)[0].item() == 0.0
    assert torch.isfinite(initial_loss(pred, target)[0])


def test_nll_gradient_wrt_sigma_sign() -> None:
    # d/dsigma [log s + r^2 / (2 s^2)] = 1/s - r^2/s^3: < 0 when |r| > s, > 0 when |r| < s.
    mu = torch.zeros(1, 3)
    y = torch.tensor([[0.5, 0.05, 0.2]])
    sigma = torch.tensor([[0.1, 0.1, 0.2]], requires_grad=True)
    gaussian_nll(mu, sigma, y).sum().backward()
    g = sigma.grad[0]
    assert g[0] < 0 and g[1] > 0
    assert g[2].abs() < 1e-5  # minimum at sigma = |r|
    expected = 1 / sigma.detach() - (y - mu) ** 2 / sigma.detach() ** 3
    torch.testing.assert_close(sigma.grad, expected)


def test_bf16_predictions_give_float32_loss() -> None:
    pred, target = _tiny()
    pred16 = {k: v.to(torch.bfloat16) for k, v in pred.items()}
    for fn in (initial_loss, refine_loss):
        total, parts = fn(pred16, target)
        assert total.dtype == torch.float32
        assert all(p.dtype == torch.float32 for p in parts.values())
        assert total.item() == pytest.approx(fn(pred, target)[0].item(), rel=2e-2)


def test_bad_arguments() -> None:
    pred, target = _tiny()
    with pytest.raises(ValueError, match="floor_loss"):
        initial_loss(pred, target, floor_loss="bce")
    with pytest.raises(KeyError, match="sigma"):
        initial_loss({k: v for k, v in pred.items() if k != "sigma"}, target)
    with pytest.raises(ValueError, match="depth"):
        refine_loss(dict(pred, depth=pred["depth"][:, :3]), target)


# --------------------------------------------------------------------------------------
# The paper's ablation semantics and our floor-term variants (floor_weight)
# --------------------------------------------------------------------------------------
H_CAM = 1.5


def _with_height(h: float = H_CAM) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    pred, target = _tiny()
    target["camera_height"] = torch.tensor([h])
    return pred, target


def test_plain_ablation_has_no_depth_term() -> None:
    """distance_aware=False is the paper's ablation: L1 floor + lam corner + ceil, no nu L_depth."""
    pred, target = _tiny()
    total, parts = refine_loss(pred, target, lam=10.0, nu=5.0, distance_aware=False)
    assert total.item() == pytest.approx(L1_FLOOR + 10.0 * L1_CORNER + L1_CEIL, rel=1e-5)
    pred["depth"] = pred["depth"] + 3.0  # the depth head no longer matters
    total2, parts2 = refine_loss(pred, target, lam=10.0, nu=5.0, distance_aware=False)
    assert total2.item() == pytest.approx(total.item(), rel=1e-6)
    assert parts2["depth"].item() != pytest.approx(parts["depth"].item())  # still logged


def test_depth_weighted_floor_only_is_nu_zero() -> None:
    pred, target = _tiny()
    total, _ = refine_loss(pred, target, lam=10.0, nu=0.0)
    assert total.item() == pytest.approx(WEIGHTED_FLOOR + 10.0 * L1_CORNER + L1_CEIL, rel=1e-5)


def test_depth2_floor_weight_hand_computed() -> None:
    pred, target = _with_height()
    # valid columns 0, 1, 3: |dy| = 0.1, 0, 0.2 and d = 1, 3, 7; weight (d^2 + h^2) / h
    expected = (0.1 * (1 + 2.25) / 1.5 + 0.0 + 0.2 * (49 + 2.25) / 1.5) / 4
    total, parts = refine_loss(pred, target, lam=10.0, nu=5.0, floor_weight="depth2")
    assert parts["floor"].item() == pytest.approx(expected, rel=1e-5)
    assert total.item() == pytest.approx(expected + 5.0 * L1_DEPTH + 10.0 * L1_CORNER + L1_CEIL, rel=1e-5)


def _huber(e: float, delta: float) -> float:
    return 0.5 * e * e / delta if abs(e) < delta else abs(e) - 0.5 * delta


def test_metric_floor_weight_hand_computed() -> None:
    pred, target = _with_height()
    # predicted floor latitudes -0.5, -0.5, -0.3 project to 1.5 / tan(0.5) = 2.7457 m and
    # 1.5 / tan(0.3) = 4.8372 m; ground-truth depths 1, 3, 7 m; Huber with delta 0.5 m
    d_hat = [1.5 / math.tan(0.5), 1.5 / math.tan(0.5), 1.5 / math.tan(0.3)]
    errs = [d_hat[0] - 1.0, d_hat[1] - 3.0, d_hat[2] - 7.0]
    assert errs[0] == pytest.approx(1.7457, abs=1e-4) and errs[1] == pytest.approx(-0.2543, abs=1e-4)
    expected = sum(_huber(e, 0.5) for e in errs) / 4
    _, parts = refine_loss(pred, target, floor_weight="metric", floor_delta=0.5, floor_max_depth=20.0)
    assert parts["floor"].item() == pytest.approx(expected, rel=1e-5)
    _, parts = refine_loss(pred, target, floor_weight="metric", floor_delta=0.0)  # L1 in metres
    assert parts["floor"].item() == pytest.approx(sum(abs(e) for e in errs) / 4, rel=1e-5)
    # camera height per sample: a (B,) tensor
    pred2 = {k: torch.cat([v, v]) for k, v in pred.items()}
    target2 = {k: torch.cat([v, v]) for k, v in target.items()}
    target2["camera_height"] = torch.tensor([H_CAM, H_CAM])
    _, parts2 = refine_loss(pred2, target2, floor_weight="metric")
    assert parts2["floor"].item() == pytest.approx(expected, rel=1e-5)


def test_metric_clip_and_gradient_past_the_horizon() -> None:
    """Depths are clipped at floor_max_depth; a boundary at or above the horizon still gets a
    finite gradient pushing it down (no dead zone, no inf)."""
    h, dmax = 1.5, 10.0
    lat_max = -math.atan(h / dmax)  # the boundary of a wall at exactly dmax
    target = {"floor": torch.tensor([[lat_max]]), "depth": torch.tensor([[30.0]]),  # GT far beyond the clip
              "ceil": torch.zeros(1, 1), "corner": torch.zeros(1, 1), "camera_height": torch.tensor([h])}
    pred = {"floor": torch.tensor([[lat_max]]), "ceil": torch.zeros(1, 1), "depth": torch.tensor([[30.0]]),
            "corner": torch.zeros(1, 1)}
    _, parts = refine_loss(pred, target, floor_weight="metric", floor_max_depth=dmax)
    assert parts["floor"].item() == pytest.approx(0.0, abs=1e-4)  # both clipped to 10 m
    for lat in (0.0, 0.2):  # at and above the horizon
        y = torch.tensor([[lat]], requires_grad=True)
        target["depth"] = torch.tensor([[4.0]])
        total, parts = refine_loss({**pred, "floor": y}, target, floor_weight="metric", floor_max_depth=dmax,
                                   floor_delta=0.0)
        total.backward()
        assert math.isfinite(parts["floor"].item()) and parts["floor"].item() > dmax - 4.0
        assert y.grad is not None and math.isfinite(y.grad.item()) and y.grad.item() > 0  # lower lat = better


def test_metric_weights_far_columns_more_than_the_paper() -> None:
    """Per radian of boundary error, the metric and depth2 terms grow like d^2, the paper's like d."""
    h = 1.5

    def grad_at(d: float, weight: str) -> float:
        y_gt = -math.atan(h / d)
        y = torch.tensor([[y_gt - 1e-3]], requires_grad=True)
        tgt = {"floor": torch.tensor([[y_gt]]), "depth": torch.tensor([[d]]), "ceil": torch.zeros(1, 1),
               "corner": torch.zeros(1, 1), "camera_height": torch.tensor([h])}
        total, _ = refine_loss({"floor": y, "ceil": torch.zeros(1, 1), "depth": torch.tensor([[d]]),
                                "corner": torch.zeros(1, 1)}, tgt, floor_weight=weight, floor_delta=0.0)
        total.backward()
        return abs(y.grad.item())

    for weight, ratio in (("depth", 8.0 / 2.0), ("depth2", (64 + 2.25) / (4 + 2.25)),
                          ("metric", (64 + 2.25) / (4 + 2.25))):
        assert grad_at(8.0, weight) / grad_at(2.0, weight) == pytest.approx(ratio, rel=0.02), weight


def test_floor_weight_arguments() -> None:
    pred, target = _tiny()
    with pytest.raises(ValueError, match="floor_weight"):
        refine_loss(pred, target, floor_weight="bogus")
    with pytest.raises(KeyError, match="camera_height"):
        refine_loss(pred, target, floor_weight="metric")
    from u2rle.train import LossConfig

    with pytest.raises(ValueError, match="floor_weight"):
        LossConfig(floor_weight="depth3")
    assert LossConfig().floor_weight == "depth"
