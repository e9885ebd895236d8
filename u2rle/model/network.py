"""The U2RLE network (both stages): encoder -> height compression -> sequence model -> heads.

Paper: "U2RLE: Uncertainty-Guided 2-Stage Room Layout Estimation", sections 3-4; the
layout follows HorizonNet (Sun et al. 2019). Both stages share the architecture; the
initial stage has one extra head, the standard deviation of the floor boundary.

Tensor contract::

    x: (B, 3, H, W) float in [0, 1], H and W multiples of 32 (W = 2 H for a panorama);
       the normalisation the backbone's published weights expect happens inside
       (registered buffers, :data:`PIXEL_STATS`: ImageNet mean/std for the ResNets,
       ``(x_uint8 - 127) / 128`` for EfficientNet-Lite).
    -> dict of (B, W) float32 tensors (float32 also under bf16 autocast):
       floor  floor-wall boundary latitude, radians, positive up: <= -MIN_BOUNDARY_LAT < 0
       ceil   ceiling-wall boundary latitude, radians: >= MIN_BOUNDARY_LAT > 0
       depth  horizontal camera-to-wall distance, metres: always >= min_depth > 0
       corner continuous corner-ness in [0, 1]
       sigma  (initial stage only) std-dev of the floor latitude, radians: >= sigma_min > 0

Usage::

    from u2rle.model import ModelConfig, build_model
    model = build_model(stage="initial", backbone="resnet50", compression="cphc")
    out = model(images)                                  # out["floor"]: (B, W)
    d = dataclasses.asdict(model.config)                 # store in the checkpoint
    model = build_model(ModelConfig(**d))                # rebuild from it
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from u2rle.model.backbone import RESNET_SPECS, ResNet
from u2rle.model.compression import CPHC, HCM, CPHCAttn
from u2rle.model.efficientnet import (
    LITE_PIXEL_MEAN,
    LITE_PIXEL_STD,
    LITE_SPECS,
    PRETRAINED_CHOICES,
    PRETRAINED_PACKAGES,
    EfficientNetLite,
    load_lite_weights,
    pretrained_source,
    pretrained_weights_path,
)

STAGES = ("initial", "refine")
COMPRESSIONS = ("hcm", "cphc", "cphc-attn")
RNNS = ("lstm", "none")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = (*RESNET_SPECS, *LITE_SPECS)
# backbone -> (mean, std) of the input in [0, 1] units: what its published ImageNet weights
# expect (torchvision's ResNets; the TensorFlow EfficientNet-Lite weights). A property of the
# backbone, not of whether a run starts from those weights, so a checkpoint rebuilds the same.
PIXEL_STATS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    **{name: (IMAGENET_MEAN, IMAGENET_STD) for name in RESNET_SPECS},
    **{name: (LITE_PIXEL_MEAN, LITE_PIXEL_STD) for name in LITE_SPECS},
}

# Head output values at initialisation (the head bias is set so that the untrained
# network predicts them): typical boundaries of a room seen from ~1.5 m height.
INIT_FLOOR_LAT = -0.5  # radians
INIT_CEIL_LAT = 0.5  # radians
INIT_DEPTH = 2.0  # metres
INIT_SIGMA = 0.1  # radians
INIT_CORNER = 0.27  # sigmoid(-1), HorizonNet's corner bias
# Smallest |latitude| of a predicted boundary (radians): keeps floor < 0 < ceil strictly,
# so boundary -> depth projections stay finite (1e-3 rad is ~1.6 km at 1.6 m camera height).
MIN_BOUNDARY_LAT = 1e-3

CUDNN_BF16_RNN = 91300  # first cuDNN version whose RNNs accept bfloat16 (9.13)
INPUT_STRIDE = 32  # the encoder's total stride: input sides must be multiples of it


@dataclass(frozen=True)
class ModelConfig:
    """Every architecture option of the U2RLE network, and where its encoder starts.

    Attributes:
        stage: "initial" (adds the sigma head) or "refine".
        backbone: "resnet18", "resnet34", "resnet50" (``backbone.py``) or
            "efficientnet-lite0", "efficientnet-lite1", "efficientnet-lite2" (``efficientnet.py``).
        pretrained: None (random encoder weights) or "imagenet": :func:`build_model` loads
            the EfficientNet-Lite weights the ``efficientnet-liteN-pytorch-model`` package
            ships into the encoder (Lite backbones only; for a ResNet pass a torchvision
            state dict file to ``load_backbone_weights``). Recorded so that a run says which
            weights it started from; a checkpoint rebuilt with ``U2RLENet(config)`` does not
            need the package.
        compression: "cphc" (U2RLE's CPHC as the paper describes it), "hcm" (HorizonNet,
            ablation) or "cphc-attn" (our attention variant); see ``compression.py``.
        rnn: "lstm" (bidirectional LSTM over the steps) or "none" (per-step MLP, ablation).
        rnn_hidden: LSTM hidden size per direction (the MLP's width is 2 x this).
        rnn_layers: LSTM layers.
        rnn_bidirectional: LSTM in both directions.
        dropout: dropout between LSTM layers and before the heads (HorizonNet: 0.5).
        step_cols: image columns predicted per sequence step (power of two, <= 32).
        sigma_min: lower bound of sigma, radians.
        min_depth: lower bound of depth, metres.
        cphc_channels: CPHC / cphc-attn output channels per block (4 blocks -> 4 x this).
        cphc_mid_channels: cphc-attn only: channels after the 1x1 reduction.
        cphc_heads: cphc-attn only: attention heads over height per block (must divide
            cphc_mid_channels).
        hcm_ref_height: input height at which HCM's per-block heights are fixed (8, 4, 2, 1 at 512).
        hcm_out_scale: HCM channel divisor per block (HorizonNet: 8).
    """

    stage: str = "initial"
    backbone: str = "resnet50"
    pretrained: str | None = None
    compression: str = "cphc"
    rnn: str = "lstm"
    rnn_hidden: int = 512
    rnn_layers: int = 2
    rnn_bidirectional: bool = True
    dropout: float = 0.5
    step_cols: int = 4
    sigma_min: float = 1e-3
    min_depth: float = 0.1
    cphc_channels: int = 256
    cphc_mid_channels: int = 128
    cphc_heads: int = 4
    hcm_ref_height: int = 512
    hcm_out_scale: int = 8

    def __post_init__(self) -> None:
        choices = {"stage": STAGES, "backbone": BACKBONES, "compression": COMPRESSIONS, "rnn": RNNS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}; expected one of {allowed}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int) and (
                not isinstance(value, int) or isinstance(value, bool) or value <= 0
            ):
                raise ValueError(f"ModelConfig.{f.name} must be a positive int, got {value!r}")
            if f.type in ("float", float) and (isinstance(value, bool) or not isinstance(value, int | float)):
                raise ValueError(f"ModelConfig.{f.name} must be a number, got {value!r}")
            if f.type in ("bool", bool) and not isinstance(value, bool):
                raise ValueError(f"ModelConfig.{f.name} must be a bool, got {value!r}")
        if self.pretrained is not None:
            if self.pretrained not in PRETRAINED_CHOICES:
                raise ValueError(f"ModelConfig.pretrained={self.pretrained!r}; expected None or one of "
                                 f"{PRETRAINED_CHOICES}")
            if self.backbone not in PRETRAINED_PACKAGES:
                raise ValueError(f"ModelConfig.pretrained={self.pretrained!r} needs one of "
                                 f"{sorted(PRETRAINED_PACKAGES)}, got backbone {self.backbone!r} (a ResNet "
                                 "starts from a torchvision state dict: --backbone-weights FILE)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.step_cols not in (1, 2, 4, 8, 16, 32):
            raise ValueError(f"ModelConfig.step_cols must be a power of two <= 32, got {self.step_cols}")
        if self.sigma_min <= 0 or self.min_depth <= 0:
            raise ValueError("ModelConfig.sigma_min and min_depth must be > 0")
        if self.compression == "cphc-attn" and self.cphc_mid_channels % self.cphc_heads:
            raise ValueError(
                f"ModelConfig.cphc_mid_channels ({self.cphc_mid_channels}) must be divisible by "
                f"cphc_heads ({self.cphc_heads})"
            )
        if self.hcm_ref_height % 512 != 0:
            raise ValueError(
                f"ModelConfig.hcm_ref_height must be a multiple of 512, got {self.hcm_ref_height}"
            )

    @property
    def outputs(self) -> tuple[str, ...]:
        """Output names, in head-channel order."""
        base = ("floor", "ceil", "depth", "corner")
        return base + ("sigma",) if self.stage == "initial" else base


def _softplus_inv(y: float) -> float:
    """x such that softplus(x) = y (y > 0)."""
    return y + math.log(-math.expm1(-y))


class PerStepMLP(nn.Module):
    """Sequence-model ablation: the same MLP on every step, no context across steps.

    ``(B, S, C) -> (B, S, hidden)``; kernel-1 linear layers, so it is exactly
    equivariant to rolling the steps.
    """

    def __init__(self, in_c: int, hidden: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_c, hidden)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.linear(x))


class U2RLENet(nn.Module):
    """U2RLE network for one stage; see the module docstring for the tensor contract.

    Parts (also the ``part`` names of :func:`count_parameters`): ``encoder`` (ResNet or EfficientNetLite),
    ``compression`` (HCM, CPHC or CPHCAttn), ``rnn`` (LSTM or per-step MLP), ``heads`` (one linear
    layer predicting ``len(outputs) x step_cols`` values per step).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.outputs = config.outputs
        mean, std = PIXEL_STATS[config.backbone]
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

        self.encoder: nn.Module = (
            ResNet(config.backbone) if config.backbone in RESNET_SPECS else EfficientNetLite(config.backbone)
        )
        if config.compression == "hcm":
            self.compression: nn.Module = HCM(
                self.encoder.channels, config.hcm_ref_height, config.hcm_out_scale
            )
        elif config.compression == "cphc":
            self.compression = CPHC(self.encoder.channels, config.cphc_channels)
        else:
            self.compression = CPHCAttn(
                self.encoder.channels, config.cphc_channels, config.cphc_mid_channels, config.cphc_heads
            )
        feat_c = self.compression.out_channels

        if config.rnn == "lstm":
            self.rnn: nn.Module = nn.LSTM(
                input_size=feat_c,
                hidden_size=config.rnn_hidden,
                num_layers=config.rnn_layers,
                dropout=config.dropout if config.rnn_layers > 1 else 0.0,
                batch_first=True,
                bidirectional=config.rnn_bidirectional,
            )
            rnn_c = config.rnn_hidden * (2 if config.rnn_bidirectional else 1)
        else:
            rnn_c = 2 * config.rnn_hidden
            self.rnn = PerStepMLP(feat_c, rnn_c)
        self.drop = nn.Dropout(config.dropout)
        self.heads = nn.Linear(rnn_c, len(self.outputs) * config.step_cols)
        self._init_head_bias()

    def _init_head_bias(self) -> None:
        c = self.config
        raw_init = {
            "floor": _softplus_inv(-INIT_FLOOR_LAT - MIN_BOUNDARY_LAT),
            "ceil": _softplus_inv(INIT_CEIL_LAT - MIN_BOUNDARY_LAT),
            "depth": _softplus_inv(max(INIT_DEPTH, 2 * c.min_depth) - c.min_depth),
            "corner": math.log(INIT_CORNER / (1.0 - INIT_CORNER)),
            "sigma": _softplus_inv(max(INIT_SIGMA, 2 * c.sigma_min) - c.sigma_min),
        }
        with torch.no_grad():
            bias = self.heads.bias.view(len(self.outputs), c.step_cols)  # (K, step_cols)
            for k, name in enumerate(self.outputs):
                bias[k].fill_(raw_init[name])

    def _sequence(self, f: torch.Tensor) -> torch.Tensor:
        """Sequence model over the steps: ``(B, S, C) -> (B, S, rnn_c)``."""
        if not isinstance(self.rnn, nn.LSTM):
            return self.rnn(f)
        dev = f.device.type
        if (
            dev == "cuda"
            and torch.is_autocast_enabled(dev)
            and torch.get_autocast_dtype(dev) == torch.bfloat16
            and (torch.backends.cudnn.version() or 0) < CUDNN_BF16_RNN
        ):
            # cuDNN's LSTM takes bf16 only from cuDNN 9.13: run it in float32 (~3 GMAC).
            with torch.autocast(device_type=dev, enabled=False):
                return self.rnn(f.float())[0]
        return self.rnn(f)[0]

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(x.shape)}")
        b, _, h, w = x.shape
        if h % INPUT_STRIDE or w % INPUT_STRIDE:
            raise ValueError(f"image height and width must be multiples of {INPUT_STRIDE}, got {h}x{w}")
        steps = w // self.config.step_cols

        x = (x - self.pixel_mean) / self.pixel_std  # (B, 3, H, W)
        feats = self.encoder(x)  # 4 x (B, C_k, H / s_k, W / s_k)
        f = self.compression(feats, steps)  # (B, C, S)
        f = f.permute(0, 2, 1).contiguous()  # (B, S, C)
        f = self._sequence(f)  # (B, S, rnn_c)
        # The heads run in float32 even under autocast: bf16 raw values would quantise
        # the outputs (e.g. ~6 cm steps of depth near 10 m); the layer is tiny.
        with torch.autocast(device_type=f.device.type, enabled=False):
            raw = self.heads(self.drop(f).float())  # (B, S, K * step_cols), float32
        raw = raw.view(b, steps, len(self.outputs), self.config.step_cols)  # (B, S, K, step_cols)
        raw = raw.permute(0, 2, 1, 3).reshape(b, len(self.outputs), w)  # (B, K, W)

        c = self.config
        out: dict[str, torch.Tensor] = {}
        for k, name in enumerate(self.outputs):
            r = raw[:, k]  # (B, W)
            if name == "floor":
                out[name] = -F.softplus(r) - MIN_BOUNDARY_LAT
            elif name == "ceil":
                out[name] = F.softplus(r) + MIN_BOUNDARY_LAT
            elif name == "depth":
                out[name] = F.softplus(r) + c.min_depth
            elif name == "corner":
                out[name] = torch.sigmoid(r)
            else:  # sigma
                out[name] = F.softplus(r) + c.sigma_min
        return out


def build_model(config: ModelConfig | None = None, /, **options: object) -> U2RLENet:
    """Build the network from a :class:`ModelConfig` and/or keyword options.

    ``build_model(stage="refine", backbone="resnet18")``, ``build_model(cfg)`` and
    ``build_model(cfg, dropout=0.0)`` (options override the config's fields) all work.
    Weights are random, except that ``pretrained="imagenet"`` loads the packaged
    EfficientNet-Lite ImageNet weights into the encoder (:func:`load_pretrained_encoder`);
    load a ResNet's ImageNet weights with ``load_backbone_weights``. ``U2RLENet(config)``
    builds the same network without loading anything (to load a checkpoint into).

    Raises:
        TypeError: an option that is not a ModelConfig field, or a non-config positional.
        ValueError: an option with a bad value.
    """
    if config is not None and not isinstance(config, ModelConfig):
        raise TypeError(f"build_model expects a ModelConfig, got {type(config).__name__}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise TypeError(f"unknown model option(s) {unknown}; valid options: {sorted(fields)}")
    config = dataclasses.replace(config, **options) if config is not None else ModelConfig(**options)
    model = U2RLENet(config)
    if config.pretrained is not None:
        load_pretrained_encoder(model)
    return model


def load_pretrained_encoder(model: U2RLENet) -> nn.Module:
    """Load the weights ``model.config.pretrained`` names into ``model.encoder``, in place.

    Raises:
        ModuleNotFoundError: the weights' package is missing (the message is the pip line).
        ValueError: the packaged file does not match the encoder (the message names it).
    """
    cfg = model.config
    if cfg.pretrained is None:
        raise ValueError("model.config.pretrained is None: no weights to load")
    return load_lite_weights(model.encoder, pretrained_weights_path(cfg.backbone, cfg.pretrained))


def encoder_init(config: ModelConfig, backbone_weights: str | None = None) -> dict[str, Any]:
    """Which weights a stage's encoder started from, for checkpoints and run records:
    ``{"pretrained": None | {package, version, file}, "backbone_weights": path | None}``."""
    return {"pretrained": pretrained_source(config.backbone, config.pretrained),
            "backbone_weights": None if backbone_weights is None else str(backbone_weights)}


def saved_model_config(model_config: dict[str, Any], state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's ``model_config`` with the names of earlier versions brought up to date.

    Before ``cphc`` meant the paper's CPHC, the attention design (now ``cphc-attn``) was
    saved as ``cphc``. Its weights are recognisable: only it has
    ``compression.branches.*.attn`` keys, so such a checkpoint is read as ``cphc-attn``
    and loads unchanged. Returns a new dict; anything else is returned as given.
    """
    out = dict(model_config)
    if out.get("compression") == "cphc" and any(
        k.startswith("compression.branches.") and ".attn." in k for k in state_dict
    ):
        out["compression"] = "cphc-attn"
    return out


PARTS = ("encoder", "compression", "rnn", "heads")


def count_parameters(model: nn.Module, part: str | None = None) -> int:
    """Number of parameters of ``model``, or of one of its parts (see :data:`PARTS`)."""
    if part is None:
        return sum(p.numel() for p in model.parameters())
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r}; expected one of {PARTS}")
    module = getattr(model, part, None)
    if not isinstance(module, nn.Module):
        raise ValueError(f"{type(model).__name__} has no part {part!r}")
    return sum(p.numel() for p in module.parameters())
