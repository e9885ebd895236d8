"""Train one U2RLE stage.

    u2rle train --stage initial --data synthetic:n=2000,seed=0 --width 512 \\
        --backbone resnet50 --compression cphc --epochs 20 --batch-size 8 --out runs/initial
    u2rle train --config train.yaml --set loss.nu=3 --set optim.lr=3e-4 --out runs/refine
    u2rle train ... --out runs/refine --resume        # continue where it stopped

The run folder gets ``config.yaml`` (the resolved config), ``metrics.json`` (per-epoch
training and validation metrics), ``last.pt`` (written every epoch, atomically) and
``best.pt`` (the epoch with the best validation ``select_metric``, in the direction
:mod:`u2rle.objectives` gives it, or the best score of a ``selector``). Resuming restores the
model, optimiser, epoch and random-number state of ``last.pt``, so a resumed run gives
the same weights as an uninterrupted one (on CPU, where kernels are deterministic).

The library function :func:`train` takes an optional ``report(metrics, checkpoint_path)``
callable, called after each epoch; the sweep pipeline passes its tracker through it. An
optional ``selector`` (see :class:`u2rle.selection.MergedSelector`) scores each epoch's
validation outputs on another objective, e.g. the refinement stage merged with the
initial stage it is trained against; ``best.pt`` is then chosen on that score.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from u2rle import __version__
from u2rle.config import from_dict, save_config, to_dict
from u2rle.data import open_spec
from u2rle.data.augment import AugmentConfig
from u2rle.data.targets import LayoutTargets
from u2rle.distributed import Replica, launch, one_worker_batches
from u2rle.losses import (
    DEFAULT_FLOOR_DELTA_M,
    DEFAULT_FLOOR_MAX_DEPTH_M,
    FLOOR_WEIGHTS,
    initial_loss,
    refine_loss,
)
from u2rle.model import ModelConfig, U2RLENet, build_model, encoder_init, load_backbone_weights, saved_model_config
from u2rle.objectives import STAGE_DEFAULT_SELECT, get_objective, select_objectives
from u2rle.runtime import autocast_context, code_revision, seed_everything

__all__ = [
    "LossConfig",
    "AugmentSection",
    "OptimConfig",
    "TrainConfig",
    "TrainResult",
    "TrainingDiverged",
    "TrainingStopped",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "model_from_checkpoint",
]

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
INIT_SCOPES = ("all", "shared")


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LossConfig:
    """Loss weights and switches (paper defaults lambda = 10, nu = 5).

    ``floor_loss``: ``"nll"`` (the initial stage's uncertainty loss) or ``"l1"`` (the
    "without uncertainty" ablation). ``distance_aware``: the refinement stage's
    distance-aware loss (depth-weighted floor term + ``nu`` L1 depth, the paper), or
    ``false``: plain L1 floor + ``lam`` corner + ceiling, no depth term (the paper's
    ablation; "depth-weighted floor only" is ``distance_aware: true, nu: 0``).
    ``floor_weight`` (refinement, when distance-aware): ``"depth"`` (the paper's
    ``|y^ - y| d``), ``"depth2"`` (ours, ``|y^ - y| (d^2 + h^2) / h``) or ``"metric"`` (ours,
    Huber in metres of the projected boundary, with ``floor_max_depth`` and
    ``floor_delta``); equations in :mod:`u2rle.losses`. Unused switches are ignored by
    the other stage.
    """

    lam: float = 10.0
    nu: float = 5.0
    floor_loss: str = "nll"
    distance_aware: bool = True
    floor_weight: str = "depth"
    floor_max_depth: float = DEFAULT_FLOOR_MAX_DEPTH_M
    floor_delta: float = DEFAULT_FLOOR_DELTA_M

    def __post_init__(self) -> None:
        if self.floor_loss not in ("nll", "l1"):
            raise ValueError(f"floor_loss must be 'nll' or 'l1', got {self.floor_loss!r}")
        if self.lam < 0 or self.nu < 0:
            raise ValueError("lam and nu must be non-negative")
        if self.floor_weight not in FLOOR_WEIGHTS:
            raise ValueError(f"floor_weight must be one of {FLOOR_WEIGHTS}, got {self.floor_weight!r}")
        if not self.floor_max_depth > 0 or self.floor_delta < 0:
            raise ValueError(f"floor_max_depth must be > 0 and floor_delta >= 0, got "
                             f"{self.floor_max_depth}, {self.floor_delta}")


@dataclass(frozen=True)
class AugmentSection:
    """Augmentation switches; ``stretch_*`` left ``None`` take the stage's paper default
    (initial: two-way ``U(1, 2)``; refinement: outward ``U(1, 2.5)``)."""

    enabled: bool = True
    flip: bool = True
    roll: bool = True
    gamma: bool = True
    stretch: str | None = None
    stretch_min: float | None = None
    stretch_max: float | None = None
    photometric: bool = False

    def build(self, stage: str) -> AugmentConfig | None:
        if not self.enabled:
            return None
        base = AugmentConfig.for_stage(stage)
        return AugmentConfig(
            flip=self.flip,
            roll=self.roll,
            gamma=self.gamma,
            gamma_max=base.gamma_max,
            stretch=self.stretch or base.stretch,
            stretch_min=base.stretch_min if self.stretch_min is None else self.stretch_min,
            stretch_max=base.stretch_max if self.stretch_max is None else self.stretch_max,
            photometric=self.photometric,
        )


@dataclass(frozen=True)
class OptimConfig:
    """Adam (0.9, 0.999) as in the paper; batch 40 and 60 epochs are its ZInD settings."""

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    epochs: int = 60
    batch_size: int = 40
    grad_clip: float | None = 5.0
    warmup_steps: int = 0
    schedule: str = "constant"
    encoder_lr_mult: float = 1.0  # the encoder's learning rate is lr x this (fine-tuning a pretrained one)
    freeze_encoder_bn: bool = False  # keep the encoder's batch-norm statistics as they start (eval mode)

    def __post_init__(self) -> None:
        if not self.encoder_lr_mult > 0:
            raise ValueError(f"encoder_lr_mult must be positive, got {self.encoder_lr_mult}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines one stage's training run (see ``u2rle train --help``).

    ``data`` / ``val_data`` are data specs (``synthetic:n=2000,seed=0``, ``zind:PATH``,
    ``horizonnet:PATH``); the train split is opened with ``split=train`` and, when
    ``val_data`` is empty, validation uses the same spec with ``split=val``.
    ``backbone_weights``: a local torchvision ImageNet ResNet state dict for the encoder.
    ``init_checkpoint``: a u2rle checkpoint to start from; the optimiser starts fresh.
    ``init_scope``: ``"all"`` (the checkpoint must have this run's stage and
    architecture; fine-tuning, e.g. synthetic -> ZInD) or ``"shared"`` (a checkpoint of
    either stage: every tensor whose name and shape match is loaded, e.g. the encoder,
    compression, LSTM and the floor / ceiling / depth / corner heads of the initial stage
    into a refinement stage; the rest, such as the initial stage's sigma head, is skipped;
    what was loaded and skipped is logged).
    ``select_metric``: the validation objective (:mod:`u2rle.objectives`) ``best.pt`` is
    chosen on, in its registered direction; ``None`` takes the stage's default
    (initial: ``depth_err_mean``; refinement: ``far_depth_err``, the walls it is for).
    ``select_fallback``: the objective used instead when ``select_metric`` (or a merged
    selector's objective) is undefined on the validation data, e.g. ``far_depth_err``
    without a wall beyond 5 m; ``None`` refuses to train then
    (:func:`u2rle.selection.resolve_selection`); ``metrics.json`` records which was used.
    ``replicas``: data-parallel processes for this stage (:mod:`u2rle.distributed`);
    ``optim.batch_size`` stays the global batch (a multiple of ``replicas``) and
    ``optim.lr`` its learning rate; ``workers`` are each replica's loader processes.
    """

    stage: str = "initial"
    data: str = "synthetic:n=2000,seed=0"
    val_data: str | None = None
    width: int = 1024
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentSection = field(default_factory=AugmentSection)
    optim: OptimConfig = field(default_factory=OptimConfig)
    precision: str = "fp32"
    channels_last: bool = False
    device: str = "auto"
    workers: int = 2
    seed: int = 0
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    select_metric: str | None = None
    select_fallback: str | None = None
    backbone_weights: str | None = None
    init_checkpoint: str | None = None
    init_scope: str = "all"
    log_every: int = 10
    replicas: int = 1

    def __post_init__(self) -> None:
        if self.stage not in ("initial", "refine"):
            raise ValueError(f"stage must be 'initial' or 'refine', got {self.stage!r}")
        if self.model.stage != self.stage:
            object.__setattr__(self, "model", dataclasses.replace(self.model, stage=self.stage))
        if self.width % 32 or self.width < 128:
            raise ValueError(f"width must be a multiple of 32 and >= 128, got {self.width}")
        if self.precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'fp16', got {self.precision!r}")
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
        if self.replicas < 1 or self.optim.batch_size % self.replicas:
            raise ValueError(f"replicas must be >= 1 and divide optim.batch_size (the global batch), got "
                             f"replicas {self.replicas}, batch_size {self.optim.batch_size}")
        if self.select_metric is None:
            object.__setattr__(self, "select_metric", STAGE_DEFAULT_SELECT[self.stage])
        get_objective(self.select_metric, "select_metric", allowed=select_objectives())  # never replaced
        if self.select_fallback is not None:
            get_objective(self.select_fallback, "select_fallback", allowed=select_objectives())
        if self.init_scope not in INIT_SCOPES:
            raise ValueError(f"init_scope must be one of {INIT_SCOPES}, got {self.init_scope!r}")

    def identity(self) -> dict[str, Any]:
        """The fields that determine the trained weights (not where or how fast: ``replicas``
        follow one worker's recipe, :mod:`u2rle.distributed`)."""
        d = to_dict(self)
        for k in ("device", "workers", "log_every", "replicas"):
            d.pop(k)
        return d


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is left intact."""


class TrainingStopped(RuntimeError):
    """``train``'s ``should_stop`` asked it to stop (at a training step or around validation);
    nothing was written after it asked."""


@dataclass
class TrainResult:
    out_dir: Path
    best_checkpoint: Path
    last_checkpoint: Path
    best_epoch: int
    best_score: float
    history: list[dict[str, Any]]


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------
def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])],
        "python": [list(x) if isinstance(x, tuple) else x for x in random.getstate()],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, model: torch.nn.Module, cfg: TrainConfig, *, optimizer=None, epoch: int = 0,
                    step: int = 0, metrics: dict | None = None, history: list | None = None,
                    best: dict | None = None) -> Path:
    """A self-describing checkpoint: config, weights, code revision, metrics (+ run state)."""
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "u2rle_version": __version__,
        "code_revision": code_revision(),
        "config": to_dict(cfg),
        "model_config": to_dict(cfg.model),
        "encoder_init": encoder_init(cfg.model, cfg.backbone_weights),  # which weights it started from
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "epoch": int(epoch),
        "step": int(step),
        "metrics": _jsonable(metrics or {}),
        "history": _jsonable(history or []),
        "best": _jsonable(best or {}),
    }
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
        ckpt["rng"] = _rng_state()
    _atomic_torch_save(ckpt, Path(path))
    return Path(path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint safely (``weights_only=True``); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise ValueError(f"{path}: not a loadable u2rle checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "model_config" not in ckpt:
        raise ValueError(f"{path}: not a u2rle checkpoint (no state_dict/model_config)")
    ckpt["model_config"] = saved_model_config(ckpt["model_config"], ckpt["state_dict"])  # older names
    if isinstance(ckpt.get("config"), dict) and isinstance(ckpt["config"].get("model"), dict):
        ckpt["config"]["model"] = saved_model_config(ckpt["config"]["model"], ckpt["state_dict"])
    return ckpt


def model_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict]:
    """Rebuild the network from the checkpoint's own config and load its weights (eval mode)."""
    ckpt = load_checkpoint(path)
    mcfg = from_dict(ModelConfig, ckpt["model_config"], f"{path}: model_config")
    model = U2RLENet(mcfg)  # its weights come from the checkpoint: no pretrained file is read
    missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise ValueError(f"{path}: weights do not match the architecture (missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]})")
    return model.to(device).eval(), ckpt


def _init_from(model: torch.nn.Module, cfg: TrainConfig) -> dict[str, list[str]]:
    """Load ``cfg.init_checkpoint``'s weights into ``model`` (see ``TrainConfig.init_scope``).

    Returns ``{"loaded": [...], "skipped": [...]}`` (parameter / buffer names; ``skipped``
    are the model's tensors left at their fresh initialisation, each with the reason).
    """
    path = cfg.init_checkpoint
    ckpt = load_checkpoint(path)
    if cfg.init_scope == "shared":
        return _init_shared(model, ckpt, str(path))
    theirs = from_dict(ModelConfig, ckpt["model_config"], f"{path}: model_config")
    # where the checkpoint's encoder once started (model.pretrained) is not architecture
    if dataclasses.replace(theirs, pretrained=None) != dataclasses.replace(cfg.model, pretrained=None):
        diff = {k: (v, getattr(cfg.model, k)) for k, v in to_dict(theirs).items()
                if getattr(cfg.model, k) != v and k != "pretrained"}
        raise ValueError(f"{path}: init_checkpoint architecture differs from this run's model: "
                         f"{{field: (checkpoint, run)}} = {diff}")
    model.load_state_dict(ckpt["state_dict"])
    log.info("initialised from %s", path)
    return {"loaded": sorted(ckpt["state_dict"]), "skipped": []}


def _head_rows(mine: torch.Tensor, theirs: torch.Tensor, my_cfg: ModelConfig, their_cfg: ModelConfig
               ) -> tuple[torch.Tensor | None, list[str]]:
    """``mine`` with the rows of every head output shared with ``theirs`` copied over.

    Returns ``(tensor, outputs left fresh)``, or ``(None, [])`` when the layers are not
    compatible (different ``step_cols`` or input width).
    """
    sc = my_cfg.step_cols
    if their_cfg.step_cols != sc or mine.shape[1:] != theirs.shape[1:] \
            or theirs.shape[0] != len(their_cfg.outputs) * sc or mine.shape[0] != len(my_cfg.outputs) * sc:
        return None, []
    out, missing = mine.clone(), []
    for k, name in enumerate(my_cfg.outputs):
        if name in their_cfg.outputs:
            j = their_cfg.outputs.index(name)
            out[k * sc:(k + 1) * sc] = theirs[j * sc:(j + 1) * sc]
        else:
            missing.append(name)
    return out, missing


def _init_shared(model: torch.nn.Module, ckpt: dict[str, Any], path: str) -> dict[str, list[str]]:
    """Load every tensor of ``ckpt`` whose name and shape match ``model``'s (cross-stage warm start)."""
    theirs: dict[str, torch.Tensor] = ckpt["state_dict"]
    mine = model.state_dict()
    their_cfg = from_dict(ModelConfig, ckpt["model_config"], f"{path}: model_config")
    load, skipped = {}, []
    for name, t in mine.items():
        src = theirs.get(name)
        if name in ("heads.weight", "heads.bias") and src is not None and tuple(src.shape) != tuple(t.shape):
            # the heads are one linear layer, output-major (K outputs x step_cols rows):
            # copy the rows of the outputs both stages have (floor, ceil, depth, corner)
            rows, missing = _head_rows(t, src, model.config, their_cfg)
            if rows is not None:
                load[name] = rows
                skipped.extend(f"{name}[{o}] (output not in checkpoint)" for o in missing)
                continue
        if src is None:
            skipped.append(f"{name} (not in checkpoint)")
        elif tuple(src.shape) != tuple(t.shape):
            skipped.append(f"{name} (shape {tuple(src.shape)} != {tuple(t.shape)})")
        else:
            load[name] = src
    unused = sorted(set(theirs) - set(mine))
    if not load:
        raise ValueError(f"{path}: init_scope 'shared' found no tensor with a matching name and shape "
                         f"(checkpoint has {len(theirs)}, model {len(mine)})")
    model.load_state_dict(load, strict=False)
    n_load = sum(int(v.numel()) for v in load.values())
    n_all = sum(int(v.numel()) for v in mine.values())
    log.info("initialised %d of %d tensors (%.1f %% of the values) from %s (stage %s); "
             "left fresh: %s; checkpoint tensors unused: %s", len(load), len(mine), 100.0 * n_load / max(1, n_all),
             path, ckpt.get("config", {}).get("stage", "?"), skipped or "none", unused or "none")
    return {"loaded": sorted(load), "skipped": skipped, "unused": unused}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=True))
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------
def _loader(ds: LayoutTargets, cfg: TrainConfig, epoch: int, replica: Replica) -> DataLoader:
    """The epoch's shuffled batches; with replicas, this replica's part of each of them."""
    gen = torch.Generator()
    gen.manual_seed(cfg.seed * 1_000_003 + epoch)  # the epoch's sample order, independent of other RNG use
    if replica.world_size > 1:
        parts = replica.shard(one_worker_batches(len(ds), cfg.optim.batch_size, gen))
        return DataLoader(ds, batch_sampler=parts, num_workers=cfg.workers, pin_memory=replica.device.type == "cuda")
    return DataLoader(
        ds,
        batch_size=cfg.optim.batch_size,
        shuffle=True,
        num_workers=cfg.workers,
        generator=gen,
        drop_last=False,
        pin_memory=replica.device.type == "cuda",
        persistent_workers=False,
    )


def _limit(samples, n: int | None):
    if n is None or n >= len(samples):
        return samples
    return [samples[i] for i in range(n)]


def _to_device(batch: dict[str, torch.Tensor], device: torch.device, channels_last: bool) -> dict[str, torch.Tensor]:
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    img = out["image"].float().div_(255.0)  # (B, 3, H, W) in [0, 1]
    out["image"] = img.contiguous(memory_format=torch.channels_last) if channels_last else img
    return out


def _loss(cfg: TrainConfig, pred: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]):
    if cfg.stage == "initial":
        return initial_loss(pred, batch, lam=cfg.loss.lam, floor_loss=cfg.loss.floor_loss)
    return refine_loss(pred, batch, lam=cfg.loss.lam, nu=cfg.loss.nu, distance_aware=cfg.loss.distance_aware,
                       floor_weight=cfg.loss.floor_weight, floor_max_depth=cfg.loss.floor_max_depth,
                       floor_delta=cfg.loss.floor_delta)


def _lr_at(cfg: OptimConfig, step: int, total: int) -> float:
    lr = cfg.lr
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "cosine":
        t = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
        return lr * 0.5 * (1 + math.cos(math.pi * t))
    return lr


def _param_groups(model: torch.nn.Module, cfg: OptimConfig) -> list[dict[str, Any]]:
    """Adam's parameter groups: one, or with ``encoder_lr_mult != 1`` the rest then the
    encoder, each with its ``lr_mult`` (the first group's lr is the one logged)."""
    if cfg.encoder_lr_mult == 1.0:
        return [{"params": list(model.parameters()), "lr_mult": 1.0}]
    enc = {id(p) for p in model.encoder.parameters()}
    return [{"params": [p for p in model.parameters() if id(p) not in enc], "lr_mult": 1.0},
            {"params": list(model.encoder.parameters()), "lr_mult": cfg.encoder_lr_mult}]


def _freeze_encoder_bn(net: torch.nn.Module) -> None:
    """Put the encoder's batch-norm layers in eval mode: their running statistics stay as
    they started (e.g. ImageNet's) and normalise with them; their affine weights still train."""
    for m in getattr(net, "module", net).encoder.modules():  # net may be a DDP wrapper
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def _open_data(cfg: TrainConfig, device: torch.device) -> tuple[list, list]:
    """The training and validation samples of ``cfg`` (limited as configured)."""
    train_samples = _limit(open_spec(cfg.data, split="train"), cfg.max_train_samples)
    # an explicit val_data spec is opened as written; otherwise the data spec's val split
    val_samples = _limit(open_spec(cfg.val_data) if cfg.val_data else open_spec(cfg.data, split="val"),
                         cfg.max_val_samples)
    if len(train_samples) == 0:
        raise ValueError(f"training data {cfg.data!r} has no samples")
    log.info("stage %s: %d train / %d val samples at %dx%d on %s (replicas %d)", cfg.stage, len(train_samples),
             len(val_samples), cfg.width // 2, cfg.width, device, cfg.replicas)
    return train_samples, val_samples


def _resume(last_path: Path, cfg: TrainConfig, model: torch.nn.Module, optimizer: torch.optim.Optimizer
            ) -> tuple[int, int, list[dict[str, Any]], dict[str, Any]]:
    """Restore ``last.pt`` into ``model`` / ``optimizer`` / the RNGs; returns
    ``(start_epoch, step, history, best)``. Refused when the config's identity differs."""
    ckpt = load_checkpoint(last_path)
    saved, mine = dict(ckpt["config"]), cfg.identity()
    # a resumed run may be extended to more epochs; everything else must match
    saved["optim"] = {**saved.get("optim", {}), "epochs": cfg.optim.epochs}
    diff = sorted(k for k in mine
                  if json.dumps(saved.get(k), sort_keys=True) != json.dumps(mine[k], sort_keys=True))
    if diff:
        raise ValueError(f"{last_path}: cannot resume, the config differs in {diff}")
    model.load_state_dict(ckpt["state_dict"])
    optimizer.load_state_dict(ckpt["optimizer"])
    _set_rng_state(ckpt["rng"])
    log.info("resumed from %s at epoch %d", last_path, int(ckpt["epoch"]) + 1)
    return int(ckpt["epoch"]) + 1, int(ckpt["step"]), list(ckpt["history"]), dict(ckpt["best"])


def _stop_if_asked(should_stop: Callable[[], bool] | None, where: str) -> None:
    if should_stop is not None and should_stop():
        raise TrainingStopped(f"asked to stop {where}")


def _run_epoch(net: torch.nn.Module, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
               train_ds: LayoutTargets, cfg: TrainConfig, replica: Replica, epoch: int, step: int,
               total_steps: int, last_path: Path, progress: bool,
               should_stop: Callable[[], bool] | None = None) -> tuple[dict[str, Any], int]:
    """One epoch of training steps, run by every replica; returns its record and the step count.

    ``net`` is the module to train (the model, or its DDP wrapper). The loss and its parts
    are averaged over the replicas every step (one small all-reduce), and with them rank 0's
    ``should_stop()``: every replica raises :class:`TrainingStopped` at the same step.
    """
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    t0 = time.perf_counter()
    device = replica.device
    net.train()
    if cfg.optim.freeze_encoder_bn:
        _freeze_encoder_bn(net)
    train_ds.set_epoch(epoch)
    replica.seed_epoch(cfg.seed, epoch)
    loader = _loader(train_ds, cfg, epoch, replica)
    sums: dict[str, float] = {}
    n_batches, skipped, data_time, t_last = 0, 0, 0.0, time.perf_counter()
    bar = tqdm(loader, desc=f"{cfg.stage} {epoch + 1}/{cfg.optim.epochs}", leave=False,
               disable=not progress) if tqdm else loader
    for batch in bar:
        data_time += time.perf_counter() - t_last
        skipped += int(batch.pop("skipped").sum())
        batch = _to_device(batch, device, cfg.channels_last)
        for group in optimizer.param_groups:
            group["lr"] = _lr_at(cfg.optim, step, total_steps) * group.get("lr_mult", 1.0)
        with autocast_context(device, cfg.precision):
            pred = net(batch["image"])
        loss, parts = _loss(cfg, pred, batch)
        # the global batch's loss and parts (the same on every replica, so all stop alike),
        # and the stop request (non-zero on every replica when rank 0's should_stop() said so)
        stop = float(should_stop is not None and bool(should_stop()))
        values = torch.cat([torch.stack([loss, *parts.values()]).detach().float(), loss.new_tensor([stop]).float()])
        seen, weight = replica.global_mean(values, len(batch["image"]))
        if float(seen[-1]) > 0:
            raise TrainingStopped(f"asked to stop at epoch {epoch + 1}, step {step}")
        seen = seen[:-1]
        if not torch.isfinite(seen[0]):
            raise TrainingDiverged(
                f"non-finite loss ({float(seen[0])}) at epoch {epoch + 1}, step {step} "
                f"(parts: { {k: float(v) for k, v in zip(parts, seen[1:], strict=True)} }); "
                f"the last good checkpoint is {last_path if last_path.exists() else 'none yet'}; "
                "try a lower optim.lr or fp32 precision")
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss * weight if weight != 1.0 else loss).backward()
        if cfg.optim.grad_clip:
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.optim.grad_clip)
        scaler.step(optimizer)
        scaler.update()
        step += 1
        n_batches += 1
        for k, v in zip(("loss", *parts), seen.tolist(), strict=True):
            sums[k] = sums.get(k, 0.0) + v
        if tqdm and progress:
            bar.set_postfix(loss=f"{sums['loss'] / n_batches:.4f}")
        t_last = time.perf_counter()
    train_time = time.perf_counter() - t0
    record: dict[str, Any] = {"epoch": epoch + 1, "step": step, "lr": optimizer.param_groups[0]["lr"]}
    record.update({f"train/{k}": v / max(1, n_batches) for k, v in sums.items()})
    record["train/skipped_samples"] = int(replica.sum(torch.tensor(skipped + len(train_ds.failures))))
    record["time/train_s"] = train_time
    record["time/data_wait_s"] = data_time
    return record, step


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    report: Callable[[dict[str, Any], Path], None] | None = None,
    progress: bool = True,
    keep_last: bool = True,
    selector: Any | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train one stage; see the module docstring. Returns where the checkpoints are.

    ``cfg.replicas > 1`` trains data-parallel (:mod:`u2rle.distributed`): this process is
    rank 0 (it validates, writes and calls ``report``), the others are spawned.

    ``keep_last=False`` deletes ``last.pt`` once the run has finished (sweeps keep only
    ``best.pt``; a run killed before the end still has its ``last.pt`` to resume from).
    ``selector``: an object with ``objective`` (:class:`u2rle.objectives.Objective`),
    ``describe()`` and ``__call__(outputs) -> dict`` (``outputs``: this epoch's
    ``{head: (N, W)}`` validation outputs); its ``"score"`` chooses ``best.pt`` and its
    other entries are recorded as ``val_merged/<name>``.
    ``should_stop``: called at every training step and before and after each validation
    (a cheap flag read, e.g. "has this stage's claim been lost"); when it returns true the
    run raises :class:`TrainingStopped` there, on every replica, writing nothing more.

    Raises:
        TrainingDiverged: the loss became non-finite (``last.pt``/``best.pt`` untouched).
        TrainingStopped: ``should_stop()`` returned true.
    """
    return launch(_train_replica, cfg.replicas, cfg.device, (cfg, Path(out_dir), resume, keep_last),
                  main_only={"report": report, "progress": progress, "selector": selector,
                             "should_stop": should_stop})


def _train_replica(replica: Replica, cfg: TrainConfig, out: Path, resume: bool, keep_last: bool,
                   report: Callable[[dict[str, Any], Path], None] | None = None, progress: bool = False,
                   selector: Any | None = None,
                   should_stop: Callable[[], bool] | None = None) -> TrainResult | None:
    """:func:`train` on one replica (rank 0 returns the result, the others ``None``)."""
    from u2rle.inference import evaluate_model  # late import: inference imports this module
    from u2rle.selection import resolve_selection

    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path, metrics_path = out / "last.pt", out / "best.pt", out / "metrics.json"
    device = replica.device
    seed_everything(cfg.seed)
    train_samples, val_samples = _open_data(cfg, device)

    model = build_model(cfg.model)
    if cfg.backbone_weights:
        load_backbone_weights(model, cfg.backbone_weights)
    if cfg.init_checkpoint:
        _init_from(model, cfg)
    model.to(device)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(_param_groups(model, cfg.optim), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                 weight_decay=cfg.optim.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.precision == "fp16" and device.type == "cuda")

    if selector is not None:
        objective, select_name = selector.objective, f"merged/{selector.objective.name}"
    else:
        objective, select_name = get_objective(cfg.select_metric, "select_metric"), cfg.select_metric
    # an objective undefined on validation is refused here, before training, or replaced by
    # the configured select_fallback (recorded in metrics.json), never silently the last epoch
    fallback = resolve_selection(objective, val_samples, cfg.width, cfg.select_fallback,
                                 f"validation data {cfg.val_data or cfg.data!r}")
    if fallback is not None:
        log.warning("%s; selecting best.pt on select_fallback %s", fallback["fallback_reason"], fallback["metric"])
        selector = None
        objective, select_name = get_objective(fallback["metric"], "select_fallback"), fallback["metric"]
    selection = {"metric": select_name, "higher_is_better": objective.higher_is_better, "split": "val",
                 **(selector.describe() if selector is not None else {}), **(fallback or {})}
    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {"epoch": -1, "score": objective.worst(), "metric": select_name}
    start_epoch, step = 0, 0
    if resume and last_path.is_file():
        start_epoch, step, history, best = _resume(last_path, cfg, model, optimizer)
    elif resume:
        log.info("--resume: no %s yet, starting fresh", last_path)
    if replica.is_main:
        save_config(cfg, out / "config.yaml")
    net = replica.wrap(model)  # model itself, or DDP over it (save / validate through model)

    train_ds = LayoutTargets(train_samples, cfg.width, cfg.augment.build(cfg.stage), seed=cfg.seed)
    steps_per_epoch = math.ceil(len(train_ds) / cfg.optim.batch_size)  # the same with replicas
    total_steps = steps_per_epoch * cfg.optim.epochs

    for epoch in range(start_epoch, cfg.optim.epochs):
        record, step = _run_epoch(net, optimizer, scaler, train_ds, cfg, replica, epoch, step, total_steps,
                                  last_path, progress, should_stop)
        if not replica.is_main:  # rank 0 validates, selects and writes
            continue
        _stop_if_asked(should_stop, f"before validating epoch {epoch + 1}")

        t1 = time.perf_counter()
        score = math.nan
        if len(val_samples):
            val, outputs = evaluate_model(model, val_samples, cfg.width, batch_size=cfg.optim.batch_size,
                                          device=device, precision=cfg.precision,
                                          channels_last=cfg.channels_last, workers=cfg.workers,
                                          stage_loss=lambda p, b: _loss(cfg, p, b), return_outputs=True)
            record.update({f"val/{k}": v for k, v in val.items() if isinstance(v, (int, float))})
            if val.get("failed"):
                record["val/failed"] = dict(val["failed"])
            if selector is not None:
                picked = selector(outputs)
                record.update({f"val_merged/{k}": float(v) for k, v in picked.items() if k != "score"})
                score = float(picked["score"])
            else:
                score = float(record.get(f"val/{select_name}", math.nan))
        record["select/score"] = score
        record["time/val_s"] = time.perf_counter() - t1
        _stop_if_asked(should_stop, f"after validating epoch {epoch + 1}")
        # no validation split: the last epoch is kept (best.pt = last.pt), never a proxy
        improved = objective.is_better(score, best["score"]) if len(val_samples) else True
        if improved:
            best = {"epoch": epoch + 1, "score": score, "metric": select_name}
        record["best_epoch"] = best["epoch"]
        history.append(record)

        save_checkpoint(last_path, model, cfg, optimizer=optimizer, epoch=epoch, step=step, metrics=record,
                        history=history, best=best)
        if improved:
            save_checkpoint(best_path, model, cfg, epoch=epoch, step=step, metrics=record, best=best)
        _write_json(metrics_path, {"stage": cfg.stage, "select_metric": select_name, "selection": selection,
                                   "best": best, "epochs": history})
        log.info("epoch %d/%d: %s", epoch + 1, cfg.optim.epochs,
                 ", ".join(f"{k}={v:.4g}" for k, v in record.items() if isinstance(v, float) and "/" in k
                           and not k.startswith(("val/depth_count", "time"))))
        if report is not None:
            report(record, best_path if improved else last_path)

    if not replica.is_main:
        return None
    if not best_path.exists():  # no epoch ran here (resumed a finished run) or all scores NaN
        if last_path.exists():
            ckpt = load_checkpoint(last_path)
            model.load_state_dict(ckpt["state_dict"])
        save_checkpoint(best_path, model, cfg, epoch=len(history) - 1, step=step,
                        metrics=history[-1] if history else {}, best=best)
    _write_json(metrics_path, {"stage": cfg.stage, "select_metric": select_name, "selection": selection,
                               "best": best, "epochs": history})
    if not keep_last:  # a finished run needs only best.pt (last.pt holds the optimiser: 3x the size)
        last_path.unlink(missing_ok=True)
    return TrainResult(out, best_path, last_path, int(best["epoch"]), float(best["score"]), history)
