"""ResNet-18/34/50 encoder in plain torch, with wrap-around horizontal padding.

The panorama is a loop in longitude, so every convolution and the stem max-pool pad
*circularly in width* and with zeros in height (HorizonNet's ``lr_pad`` idea, applied
to every layer including the max-pool, which HorizonNet left zero-padded). With that,
rolling the input by a multiple of 32 columns rolls every feature map by the same
amount in its own resolution.

Parameter and buffer names are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer1.0.downsample.0``, ...; no ``fc``), so an ImageNet state_dict saved from
torchvision loads with :func:`load_backbone_weights`. ``WrapConv2d`` subclasses
``nn.Conv2d`` for the same reason: its ``weight``/``bias`` sit at the same keys.
The bottleneck puts its stride on the 3x3 convolution (torchvision's "ResNet v1.5").

Tensor contract::

    ResNet(name)(x): x (B, 3, H, W), H and W multiples of 32
        -> [f1 (B, C1, H/4, W/4), f2 (B, C2, H/8, W/8),
            f3 (B, C3, H/16, W/16), f4 (B, C4, H/32, W/32)]
    C = (64, 128, 256, 512) for resnet18/34, (256, 512, 1024, 2048) for resnet50.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

# name -> (block type, blocks per stage)
RESNET_SPECS: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}


def wrap_pad_width(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Pad the last (width) axis circularly: ``(..., W) -> (..., W + 2 pad)``.

    ``torch.cat`` rather than ``F.pad(mode="circular")`` because it keeps a
    channels_last layout (``F.pad`` returns a contiguous tensor).
    """
    if pad == 0:
        return x
    return torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1)


class WrapConv2d(nn.Conv2d):
    """``nn.Conv2d`` that pads circularly in width and with zeros in height.

    ``padding`` is given as for ``nn.Conv2d`` (int or (ph, pw)); the convolution itself
    then runs with padding ``(ph, 0)`` on the width-wrapped input.
    Shapes are those of ``nn.Conv2d``: ``(B, Cin, H, W) -> (B, Cout, H', W')``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int],
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 0,
        bias: bool = True,
        groups: int = 1,
    ) -> None:
        ph, pw = (padding, padding) if isinstance(padding, int) else padding
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=(ph, 0), bias=bias,
                         groups=groups)
        self.width_pad = pw

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._conv_forward(wrap_pad_width(x, self.width_pad), self.weight, self.bias)


class WrapMaxPool2d(nn.Module):
    """3x3 stride-2 max-pool of the ResNet stem, wrapping in width.

    Height uses max-pool's implicit -inf padding, which equals zero padding here because
    the input comes out of a ReLU. ``(B, C, H, W) -> (B, C, H/2, W/2)``.
    """

    def __init__(self, kernel_size: int = 3, stride: int = 2, padding: int = 1) -> None:
        super().__init__()
        self.kernel_size, self.stride, self.padding = kernel_size, stride, padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = wrap_pad_width(x, self.padding)
        return F.max_pool2d(x, self.kernel_size, self.stride, padding=(self.padding, 0))


def conv3x3(in_c: int, out_c: int, stride: int = 1) -> WrapConv2d:
    return WrapConv2d(in_c, out_c, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_c: int, out_c: int, stride: int = 1) -> nn.Conv2d:
    # A 1x1 convolution has no padding, so a plain nn.Conv2d is already wrap-safe.
    return nn.Conv2d(in_c, out_c, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """ResNet-18/34 block: ``(B, Cin, H, W) -> (B, C, H/s, W/s)``."""

    expansion = 1

    def __init__(self, in_c: int, c: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_c, c, stride)
        self.bn1 = nn.BatchNorm2d(c)
        self.conv2 = conv3x3(c, c)
        self.bn2 = nn.BatchNorm2d(c)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """ResNet-50 block (stride on the 3x3): ``(B, Cin, H, W) -> (B, 4 C, H/s, W/s)``."""

    expansion = 4

    def __init__(self, in_c: int, c: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = conv1x1(in_c, c)
        self.bn1 = nn.BatchNorm2d(c)
        self.conv2 = conv3x3(c, c, stride)
        self.bn2 = nn.BatchNorm2d(c)
        self.conv3 = conv1x1(c, c * self.expansion)
        self.bn3 = nn.BatchNorm2d(c * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)



def init_conv_bn(module: nn.Module) -> None:
    """The encoders' random start: He-normal convolutions (fan-out), unit-scale zero-shift batch norms."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

class ResNet(nn.Module):
    """ResNet encoder returning the four stage features (see the module docstring)."""

    def __init__(self, name: str = "resnet50") -> None:
        super().__init__()
        if name not in RESNET_SPECS:
            raise ValueError(f"unknown backbone {name!r}; expected one of {sorted(RESNET_SPECS)}")
        kind, layers = RESNET_SPECS[name]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.name = name
        self.conv1 = WrapConv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = WrapMaxPool2d(3, 2, 1)
        self._in_c = 64
        self.layer1 = self._make_layer(block, 64, layers[0], stride=1)
        self.layer2 = self._make_layer(block, 128, layers[1], stride=2)
        self.layer3 = self._make_layer(block, 256, layers[2], stride=2)
        self.layer4 = self._make_layer(block, 512, layers[3], stride=2)
        self.channels: tuple[int, int, int, int] = tuple(c * block.expansion for c in (64, 128, 256, 512))
        init_conv_bn(self)

    def _make_layer(self, block: type[nn.Module], c: int, n: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._in_c != c * block.expansion:
            downsample = nn.Sequential(
                conv1x1(self._in_c, c * block.expansion, stride), nn.BatchNorm2d(c * block.expansion)
            )
        blocks = [block(self._in_c, c, stride, downsample)]
        self._in_c = c * block.expansion
        blocks += [block(self._in_c, c) for _ in range(1, n)]
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, 64, H/4, W/4)
        f1 = self.layer1(x)  # (B, C1, H/4, W/4)
        f2 = self.layer2(f1)  # (B, C2, H/8, W/8)
        f3 = self.layer3(f2)  # (B, C3, H/16, W/16)
        f4 = self.layer4(f3)  # (B, C4, H/32, W/32)
        return [f1, f2, f3, f4]


def load_backbone_weights(model_or_backbone: nn.Module, path: str | Path) -> nn.Module:
    """Load a local ImageNet state_dict into the encoder, in place.

    Args:
        model_or_backbone: a :class:`ResNet` or
            :class:`~u2rle.model.efficientnet.EfficientNetLite`, or any module holding one
            as ``.encoder`` (the full U2RLE network).
        path: for a ResNet, a file written by ``torch.save(torchvision_resnet.state_dict(), path)``
            (``fc.*`` keys are ignored); for EfficientNet-Lite, a state dict in the
            EfficientNet-PyTorch layout (:func:`~u2rle.model.efficientnet.load_lite_weights`).
            Nothing is downloaded.

    Returns:
        The encoder that was loaded.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is unreadable or not a state_dict, or its keys / shapes do
            not match the encoder (the message names the file and the keys).
    """
    from u2rle.model.efficientnet import EfficientNetLite, load_lite_weights  # it imports this module

    encoders = (ResNet, EfficientNetLite)
    encoder = model_or_backbone if isinstance(model_or_backbone, encoders) else None
    if encoder is None:
        encoder = getattr(model_or_backbone, "encoder", None)
        if not isinstance(encoder, encoders):
            raise TypeError(
                f"expected an encoder (ResNet, EfficientNetLite) or a module with one as .encoder, "
                f"got {type(model_or_backbone)}"
            )
    if isinstance(encoder, EfficientNetLite):
        return load_lite_weights(encoder, path)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights file not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip / torch errors all mean "not a readable state_dict"
        raise ValueError(f"could not read backbone weights from {path}: {exc}") from exc
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} does not hold a state_dict (a mapping of names to tensors)")

    check_and_load(encoder, {k: v for k, v in state.items() if not k.startswith("fc.")}, path)
    return encoder


def check_and_load(encoder: nn.Module, state: Mapping[str, torch.Tensor], path: Path | str) -> None:
    """Load ``state`` into ``encoder`` strictly, or raise ValueError naming ``path`` and the
    missing / unexpected / mis-shaped keys."""
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = sorted(
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if state[k].shape != own[k].shape
    )
    if missing or unexpected or mismatched:
        lines = [f"backbone weights in {path} do not match {getattr(encoder, 'name', type(encoder).__name__)}:"]
        for title, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)):
            if keys:
                shown = ", ".join(keys[:10]) + (f", ... ({len(keys)} in all)" if len(keys) > 10 else "")
                lines.append(f"  {title} keys: {shown}")
        raise ValueError("\n".join(lines))
    encoder.load_state_dict(state, strict=True)
