"""Model inputs and per-column targets from layout samples, as a torch ``Dataset``.

Each item is a dict of tensors at one resolution (``W`` a multiple of 32, ``H = W/2``):

============  =============  ========================================================
key           shape / dtype  meaning
============  =============  ========================================================
``image``     (3, H, W) u8   RGB panorama (the model scales to [0, 1] and normalises)
``floor``     (W,) f32       floor-wall boundary latitude, radians, positive up
``ceil``      (W,) f32       ceiling-wall boundary latitude
``depth``     (W,) f32       horizontal wall distance, metres
``corner``    (W,) f32       ``0.96 ** dist`` to the nearest visible corner (columns)
``valid``     (W,) bool      columns with a finite wall within ``max_depth``
``camera_height``  () f32    metres
``ceiling_height`` () f32    metres
``index``     () i64         position in the underlying sample list
``skipped``   () i64         bad samples passed over to produce this item (counted
                             by the training loop, since worker processes cannot
                             report back otherwise)
============  =============  ========================================================

Augmentation draws come from ``np.random.default_rng([seed, epoch, index])``, so an
item is a pure function of ``(seed, epoch, index)``: deterministic across processes,
worker counts and access order. Call :meth:`LayoutTargets.set_epoch` each epoch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from u2rle import geometry
from u2rle.data.augment import AugmentConfig, augment
from u2rle.data.sample import LayoutSample, check_width

__all__ = ["LayoutTargets", "TargetConfig", "sample_targets"]


@dataclass(frozen=True)
class TargetConfig:
    """Target options: corner decay base (HorizonNet 0.96) and the farthest valid wall (m)."""

    corner_base: float = 0.96
    max_depth: float = 50.0


def sample_targets(
    polygon: np.ndarray,
    occluders: Sequence[np.ndarray],
    width: int,
    camera_height: float,
    ceiling_height: float,
    cfg: TargetConfig = TargetConfig(),
) -> dict[str, np.ndarray]:
    """Per-column targets ``floor, ceil, depth, corner, valid`` for one layout (numpy)."""
    floor, ceil, depth = geometry.polygon_columns(polygon, width, camera_height, ceiling_height, occluders)
    corners = geometry.visible_corner_columns(polygon, width, occluders)
    corner = geometry.corner_target(corners, width, cfg.corner_base)
    valid = np.isfinite(depth) & (depth <= cfg.max_depth)
    depth = np.where(valid, depth, cfg.max_depth)
    floor = np.where(valid, floor, geometry.depth_to_floor_lat(cfg.max_depth, camera_height))
    ceil = np.where(valid, ceil, geometry.depth_to_ceil_lat(cfg.max_depth, camera_height, ceiling_height))
    return {"floor": floor, "ceil": ceil, "depth": depth, "corner": corner, "valid": valid}


class LayoutTargets(Dataset):
    """Turn :class:`LayoutSample` s into model inputs and targets (see module docstring).

    Args:
        samples: any sequence of samples (``open_dataset(...)``).
        width: panorama width, a multiple of 32.
        augment_cfg: augmentation draws, or ``None`` for evaluation (no augmentation).
        seed: base seed of the augmentation draws.
        target_cfg: corner base and maximum depth.
        skip_bad: when loading or target computation of an item fails, return another
            (the next index) instead of raising, and count the failure in ``failures``
            (per worker process). ``False`` raises with the sample's name.
    """

    def __init__(
        self,
        samples: Sequence[LayoutSample],
        width: int,
        augment_cfg: AugmentConfig | None = None,
        seed: int = 0,
        target_cfg: TargetConfig = TargetConfig(),
        skip_bad: bool = True,
    ) -> None:
        self.samples = samples
        self.width = check_width(width)
        self.augment_cfg = augment_cfg
        self.seed = int(seed)
        self.epoch = 0
        self.target_cfg = target_cfg
        self.skip_bad = skip_bad
        self.failures: dict[str, str] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (set before the loader iterates)."""
        self.epoch = int(epoch)

    def item(self, index: int) -> dict[str, torch.Tensor]:
        """The item at ``index``; raises on a bad sample."""
        s = self.samples[index]
        image = s.load_image(self.width)
        polygon, occluders = s.polygon_m, tuple(s.occluders_m)
        if self.augment_cfg is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            image, polygon, occluders, _ = augment(image, polygon, occluders, self.augment_cfg, rng)
        t = sample_targets(polygon, occluders, self.width, s.camera_height_m, s.ceiling_height_m, self.target_cfg)
        out = {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in t.items() if k != "valid"}
        out["valid"] = torch.from_numpy(t["valid"])
        out["image"] = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))  # (3, H, W) uint8
        out["camera_height"] = torch.tensor(s.camera_height_m, dtype=torch.float32)
        out["ceiling_height"] = torch.tensor(s.ceiling_height_m, dtype=torch.float32)
        out["index"] = torch.tensor(index, dtype=torch.int64)
        return out

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not self.skip_bad:
            out = self.item(index)
            out["skipped"] = torch.tensor(0, dtype=torch.int64)
            return out
        n = len(self)
        for attempt in range(min(n, 16)):
            i = (index + attempt) % n
            try:
                out = self.item(i)
                out["skipped"] = torch.tensor(attempt, dtype=torch.int64)
                return out
            except (ValueError, OSError) as exc:
                name = getattr(self.samples[i], "name", str(i))
                self.failures[name] = str(exc)
        raise RuntimeError(f"16 consecutive samples failed to load, starting at index {index}: {self.failures}")
