"""Inference-time folding of BatchNorm into the convolution before it, and pointwise fusion.

In eval mode ``BN(conv(x)) = conv'(x)`` with ``w' = w * g / sqrt(v + eps)`` (per output
channel) and ``b' = (b - m) * g / sqrt(v + eps) + beta``: one pass over the activations
fewer per convolution. It is exact in real arithmetic and changes float rounding only (in
fp32 the outputs move by about 1e-6, far inside the bf16 tolerance the tests use), so
:class:`u2rle.predict.Predictor` applies it in every precision unless asked for the
reference arithmetic (``fuse=False``, ``u2rle predict --no-fuse``).

Only the pairs the encoders and compressions are built from are folded, each where its
``forward`` applies the BN directly to that convolution's output: the ResNet stem
(``conv1``/``bn1``), the blocks' ``convK``/``bnK``, the EfficientNet-Lite stem
(``_conv_stem``/``_bn0``) and its blocks' expansion, depthwise and projection convolutions
(``_bn0..2``), and ``nn.Sequential`` runs of ``Conv2d, BatchNorm2d`` (downsample branches,
compression layers). A folded BN becomes ``nn.Identity``.

On the CPU, :func:`fuse_pointwise` then turns each folded ``conv -> ReLU`` and
``conv -> + identity -> ReLU`` into one oneDNN convolution with the ReLU (and the add) as
post-ops: the elementwise passes over the activations that the epilogues absorb cost as
much as the convolutions themselves in a bf16 forward on the CPU, and about 40 % of an fp32
ResNet-50 forward. :class:`u2rle.predict.Predictor` applies it on the CPU, with its weights
in bf16 for bf16 and in fp32 for fp32.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from u2rle.model.backbone import BasicBlock, Bottleneck, ResNet
from u2rle.model.efficientnet import EfficientNetLite, MBConv

__all__ = ["FusedConv2d", "fold_batchnorm", "fuse_pointwise", "pointwise_fusion_available"]

_PAIRS = {ResNet: (("conv1", "bn1"),), BasicBlock: (("conv1", "bn1"), ("conv2", "bn2")),
          Bottleneck: (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3")),
          EfficientNetLite: (("_conv_stem", "_bn0"),),
          MBConv: (("_expand_conv", "_bn0"), ("_depthwise_conv", "_bn1"), ("_project_conv", "_bn2"))}


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    if not bn.track_running_stats or bn.running_mean is None:
        raise ValueError("a BatchNorm without running statistics cannot be folded")
    return fuse_conv_bn_eval(conv, bn)


@torch.no_grad()
def fold_batchnorm(model: nn.Module) -> int:
    """Fold every foldable BatchNorm of ``model`` (eval mode) into its convolution, in place.

    Returns the number of BatchNorm layers folded. Raises ``RuntimeError`` in training mode
    (the batch statistics of training cannot be folded).
    """
    if model.training:
        raise RuntimeError("fold_batchnorm needs a model in eval mode")
    n = 0
    for module in list(model.modules()):
        for kind, pairs in _PAIRS.items():
            if type(module) is kind:
                for c, b in pairs:
                    conv, bn = getattr(module, c, None), getattr(module, b, None)  # MBConv: no expansion at x1
                    if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                        setattr(module, c, _fold(conv, bn))
                        setattr(module, b, nn.Identity())
                        n += 1
        if isinstance(module, nn.Sequential):
            layers = list(module)
            for i in range(len(layers) - 1):
                if isinstance(layers[i], nn.Conv2d) and isinstance(layers[i + 1], nn.BatchNorm2d):
                    module[i] = _fold(layers[i], layers[i + 1])
                    module[i + 1] = nn.Identity()
                    n += 1
    return n


# --------------------------------------------------------------------------------------
# Pointwise fusion on the CPU (oneDNN post-ops)
# --------------------------------------------------------------------------------------
def pointwise_fusion_available(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> bool:
    """Whether :func:`fuse_pointwise` can run in ``dtype``: a CPU device and torch built with
    oneDNN; for bf16 also a CPU whose instructions oneDNN's bf16 convolutions need (AVX-512
    BW/VL/DQ or AVX-NE-CONVERT: an AVX2-only CPU runs bf16 only through autocast's fallback)."""
    if not (torch.device(device).type == "cpu" and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    if dtype == torch.bfloat16:
        check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        return bool(check is not None and check())
    return True


class FusedConv2d(nn.Module):
    """A (BN-folded) convolution with its ReLU, or its residual add + ReLU, as one oneDNN call.

    ``forward(x)`` is ``relu(conv(x))`` (``relu=True``) or ``conv(x)``;
    ``forward(x, other)`` is ``relu(conv(x) + other)``. Shapes are those of the wrapped
    ``nn.Conv2d`` (a :class:`~u2rle.model.backbone.WrapConv2d` keeps its circular width
    padding). The weights are held in ``dtype``; the input is cast to it, so the module runs
    the same inside or outside an autocast region. Outputs are channels-last.
    """

    def __init__(self, conv: nn.Conv2d, relu: bool, dtype: torch.dtype) -> None:
        super().__init__()
        if conv.padding_mode != "zeros":
            raise ValueError(f"cannot fuse a convolution with padding_mode={conv.padding_mode!r}")
        self.weight = nn.Parameter(conv.weight.detach().to(dtype), requires_grad=False)
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().to(dtype), requires_grad=False)
        self.width_pad = int(getattr(conv, "width_pad", 0))
        self.padding, self.stride = list(conv.padding), list(conv.stride)
        self.dilation, self.groups = list(conv.dilation), conv.groups
        self.relu = relu
        self._packed: torch.Tensor | bool | None = None  # oneDNN's blocked weight, made on first use

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_packed"] = None  # an opaque oneDNN tensor: rebuilt from ``weight`` after a copy
        return state

    def _weight(self, x: torch.Tensor) -> torch.Tensor:
        """The weight reordered once into oneDNN's blocked layout (the plain tensor is otherwise
        reordered on every call; the blocked one serves any batch size); the plain weight
        where the reorder is unavailable."""
        if self._packed is None:
            try:
                self._packed = torch._C._nn.mkldnn_reorder_conv2d_weight(
                    self.weight.to_mkldnn(), self.padding, self.stride, self.dilation, self.groups, list(x.shape))
            except (RuntimeError, AttributeError):
                self._packed = False
        return self.weight if self._packed is False else self._packed

    def forward(self, x: torch.Tensor, other: torch.Tensor | None = None) -> torch.Tensor:
        from u2rle.model.backbone import wrap_pad_width

        # channels-last in and out: oneDNN's native layout (its fallback for plain NCHW
        # tensors lacks the bf16 add + ReLU)
        cl = torch.channels_last
        x = wrap_pad_width(x.to(self.weight.dtype).contiguous(memory_format=cl), self.width_pad)
        args = (self._weight(x), self.bias, self.padding, self.stride, self.dilation, self.groups)
        if other is None:
            return torch.ops.mkldnn._convolution_pointwise(x, *args, "relu" if self.relu else "none", [], None)
        if not self.relu:
            raise ValueError("the residual form is conv + add + ReLU")
        other = other.to(self.weight.dtype).contiguous(memory_format=cl)
        return torch.ops.mkldnn._convolution_pointwise.binary(x, other, *args, "add", None, "relu", [], None)

    def extra_repr(self) -> str:
        o, i = self.weight.shape[:2]
        return f"{i * self.groups}, {o}, kernel={tuple(self.weight.shape[2:])}, stride={tuple(self.stride)}, " \
               f"relu={self.relu}, dtype={self.weight.dtype}"


class _FusedBlock(nn.Module):
    """A residual block whose last convolution carries the residual add and the ReLU."""

    def __init__(self, block: BasicBlock | Bottleneck, dtype: torch.dtype) -> None:
        super().__init__()
        self.convs = nn.ModuleList(FusedConv2d(getattr(block, c), True, dtype) for c, _ in _PAIRS[type(block)])
        ds = block.downsample
        self.downsample = None if ds is None else FusedConv2d(ds[0], False, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        for conv in self.convs[:-1]:
            x = conv(x)
        return self.convs[-1](x, identity)


def _folded(module: nn.Module, pairs: tuple[tuple[str, str], ...]) -> bool:
    return all(isinstance(getattr(module, b), nn.Identity) for _, b in pairs)


@torch.no_grad()
def fuse_pointwise(model: nn.Module, dtype: torch.dtype = torch.bfloat16) -> int:
    """Replace each folded ``conv -> ReLU`` and ``conv -> + identity -> ReLU`` of ``model``
    by one oneDNN convolution with the ReLU (and the add) as post-ops, in place.

    Run after :func:`fold_batchnorm` (an unfolded BN between the two is left alone): the
    residual blocks, the ResNet stem and ``nn.Sequential`` runs of ``conv, Identity, ReLU``
    (the compression layers). The fused layers compute in ``dtype`` (bf16 on the CPU: the
    elementwise passes the convolutions' epilogues absorb were ~40 % of a bf16 forward);
    everything else is untouched. Returns the number of convolutions fused. Raises
    ``RuntimeError`` in training mode or where :func:`pointwise_fusion_available` is false
    for ``dtype``.
    """
    if model.training:
        raise RuntimeError("fuse_pointwise needs a model in eval mode")
    if not pointwise_fusion_available("cpu", dtype):
        raise RuntimeError(f"pointwise fusion in {dtype} needs torch built with oneDNN (mkldnn)"
                           + (" and a CPU with oneDNN's bf16 instructions" if dtype == torch.bfloat16 else ""))
    n = 0
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if type(child) in (BasicBlock, Bottleneck) and _folded(child, _PAIRS[type(child)]) and (
                    child.downsample is None or isinstance(child.downsample[1], nn.Identity)):
                fused = _FusedBlock(child, dtype)
                setattr(module, name, fused)
                n += len(fused.convs) + (fused.downsample is not None)
        if type(module) is ResNet and isinstance(module.bn1, nn.Identity) and not isinstance(module.conv1, FusedConv2d):
            module.conv1, module.relu = FusedConv2d(module.conv1, True, dtype), nn.Identity()
            n += 1
        if isinstance(module, nn.Sequential):
            layers = list(module)
            for i in range(len(layers) - 2):
                if (isinstance(layers[i], nn.Conv2d) and isinstance(layers[i + 1], nn.Identity)
                        and isinstance(layers[i + 2], nn.ReLU)):
                    module[i], module[i + 2] = FusedConv2d(layers[i], True, dtype), nn.Identity()
                    n += 1
    return n
