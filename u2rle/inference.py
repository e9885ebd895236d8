"""Running trained stages: batched forward passes, validation metrics, cached predictions.

The functions here are shared by training (per-epoch validation), ``u2rle evaluate``,
``u2rle predict`` and the sweep trials, so that every number comes from one code path.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from u2rle import geometry
from u2rle.data.sample import LayoutSample
from u2rle.data.targets import LayoutTargets
from u2rle.metrics import LayoutEvaluator
from u2rle.predictions import PredictionSet
from u2rle.runtime import autocast_context

__all__ = ["forward_images", "run_stage", "evaluate_model", "predict_dataset", "gt_polygons"]


@torch.no_grad()
def forward_images(
    model: torch.nn.Module,
    images: torch.Tensor,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    channels_last: bool = False,
) -> dict[str, np.ndarray]:
    """One forward pass in eval mode.

    Args:
        images: ``(B, 3, H, W)`` uint8 or float in [0, 1].

    Returns:
        ``{key: (B, W) float64 array}`` for each model output.
    """
    device = torch.device(device)
    x = images.to(device)
    x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    model.eval()
    with autocast_context(device, precision):
        out = model(x)
    return {k: v.detach().float().cpu().numpy().astype(np.float64) for k, v in out.items()}


def _loader(samples: Sequence[LayoutSample], width: int, batch_size: int, workers: int) -> DataLoader:
    ds = LayoutTargets(samples, width, augment_cfg=None, skip_bad=False)
    return DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=workers)


@torch.no_grad()
def run_stage(
    model: torch.nn.Module,
    samples: Sequence[LayoutSample],
    width: int,
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    channels_last: bool = False,
    workers: int = 0,
    stage_loss: Callable | None = None,
) -> tuple[dict[str, np.ndarray], float | None]:
    """Predict every sample; returns ``({key: (N, W)}, mean loss or None)``."""
    outs: dict[str, list[np.ndarray]] = {}
    loss_sum, n = 0.0, 0
    device = torch.device(device)
    for batch in _loader(samples, width, batch_size, workers):
        pred = forward_images(model, batch["image"], device, precision, channels_last)
        for k, v in pred.items():
            outs.setdefault(k, []).append(v)
        if stage_loss is not None:
            tgt = {k: v.to(device) for k, v in batch.items() if k not in ("image",)}
            loss, _ = stage_loss({k: torch.from_numpy(v).to(device) for k, v in pred.items()}, tgt)
            loss_sum += float(loss) * len(batch["index"])
            n += len(batch["index"])
    stacked = {k: np.concatenate(v) for k, v in outs.items()}
    return stacked, (loss_sum / n if n else None)


def gt_polygons(samples: Sequence[LayoutSample]) -> list[np.ndarray]:
    """The ground-truth floor polygons scored by IoU: what each camera sees.

    A per-column boundary can only describe the visible floor, so walls hidden behind a
    corner are not held against a prediction (ZInD's ``layout_visible`` is the same idea).
    """
    return [geometry.visibility_polygon(s.polygon_m, s.occluders_m) for s in samples]


def predict_dataset(
    initial: torch.nn.Module,
    samples: Sequence[LayoutSample],
    width: int,
    refine: torch.nn.Module | None = None,
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    channels_last: bool = False,
    workers: int = 0,
) -> PredictionSet:
    """Both stages' per-column outputs for ``samples``, cached with the ground truth."""
    init_out, _ = run_stage(initial, samples, width, batch_size, device, precision, channels_last, workers)
    if "sigma" not in init_out:
        raise ValueError("the initial-stage model has no sigma head (is it a refinement checkpoint?)")
    preds: dict[str, Any] = {
        "init_floor_lat": init_out["floor"],
        "init_sigma_lat": init_out["sigma"],
        "init_ceil_lat": init_out["ceil"],
        "init_depth_m": init_out["depth"],
    }
    if refine is not None:
        ref_out, _ = run_stage(refine, samples, width, batch_size, device, precision, channels_last, workers)
        preds.update(ref_floor_lat=ref_out["floor"], ref_ceil_lat=ref_out["ceil"], ref_depth_m=ref_out["depth"])
    pset = PredictionSet.from_samples(samples, width, **preds)
    pset.gt_polygons = gt_polygons(samples)
    return pset


def evaluate_model(
    model: torch.nn.Module,
    samples: Sequence[LayoutSample],
    width: int,
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    channels_last: bool = False,
    workers: int = 0,
    stage_loss: Callable | None = None,
    return_outputs: bool = False,
) -> dict[str, Any] | tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Validation metrics of one stage (its floor boundary) plus its loss when given.

    ``return_outputs=True`` also returns the raw ``{head: (N, W)}`` outputs (for a
    selector that scores them merged with another stage, without a second pass).
    """
    out, loss = run_stage(model, samples, width, batch_size, device, precision, channels_last, workers, stage_loss)
    cols = [s.columns(width) for s in samples]
    gt_floor = np.stack([c[0] for c in cols])
    gt_depth = np.stack([c[2] for c in cols])
    ev = LayoutEvaluator()
    ev.process(
        out["floor"],
        gt_depth,
        np.array([s.camera_height_m for s in samples]),
        gt_polygons(samples),
        gt_floor_lat=gt_floor,
        valid=np.isfinite(gt_depth),
        pred_ceil_lat=out.get("ceil"),
        gt_ceiling_height_m=np.array([s.ceiling_height_m for s in samples]),
        sigma_lat=out.get("sigma"),
        pred_depth_head_m=out.get("depth"),
    )
    metrics = ev.evaluate()
    if loss is not None:
        metrics["loss"] = loss
    return (metrics, out) if return_outputs else metrics
