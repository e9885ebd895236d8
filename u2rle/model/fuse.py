"""Inference-time folding of BatchNorm into the convolution before it.

In eval mode ``BN(conv(x)) = conv'(x)`` with ``w' = w * g / sqrt(v + eps)`` (per output
channel) and ``b' = (b - m) * g / sqrt(v + eps) + beta``: one pass over the activations
fewer per convolution. It is exact in real arithmetic and changes float rounding, so
:class:`u2rle.predict.Predictor` applies it only in the reduced precisions (bf16 / fp16),
whose results differ from fp32 anyway; fp32 inference keeps the reference arithmetic.

Only the pairs the encoders and compressions are built from are folded, each where its
``forward`` applies the BN directly to that convolution's output: the ResNet stem
(``conv1``/``bn1``), the blocks' ``convK``/``bnK``, and ``nn.Sequential`` runs of
``Conv2d, BatchNorm2d`` (downsample branches, compression layers). A folded BN becomes
``nn.Identity``.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from u2rle.model.backbone import BasicBlock, Bottleneck, ResNet

__all__ = ["fold_batchnorm"]

_PAIRS = {ResNet: (("conv1", "bn1"),), BasicBlock: (("conv1", "bn1"), ("conv2", "bn2")),
          Bottleneck: (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))}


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
                    conv, bn = getattr(module, c), getattr(module, b)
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
