"""Height compression: four encoder feature maps -> one feature vector per step of columns.

All three modules map the ResNet block features (see ``backbone.py``)::

    [f1 (B, C1, H/4, W/4), f2 (B, C2, H/8, W/8), f3 (B, C3, H/16, W/16), f4 (B, C4, H/32, W/32)]
        -> (B, out_channels, S)      S = W / step_cols steps (256 at W = 1024, step_cols = 4)

and work for any input height that is a multiple of 32. Every width operation wraps
around (the panorama is a loop), so rolling the image by 32 k columns rolls the output
by 32 k / step_cols steps. ``ModelConfig.compression`` names them:

* ``hcm`` -> :class:`HCM`, HorizonNet's height compression (Sun et al. 2019), the ablation
  baseline: per block, height-halving convolutions, then channel and height reshaped
  together (32x8, 64x4, 128x2, 256x1 -> 1024 with ResNet-50); ~45 M parameters.
* ``cphc`` -> :class:`CPHC`, U2RLE's Channel-Preserving Height Compression as the paper
  describes it (main text, section "Channel-preserving Height Compression", and the
  supplement): blocks 1-4 each go through their own branch of "convolution, pooling, and
  up-sampling" to 256 x 1 x 256 (channels x height x width at W = 1024), and the four are
  concatenated along channels (1024 per column step). Height is pooled to 1, never
  reshaped into channels.
* ``cphc-attn`` -> :class:`CPHCAttn`, an alternative of ours (not the paper's): learned
  attention over height plus a soft-argmax row coordinate per column, with a 128-channel
  bottleneck.

CPHC: what the paper fixes and what we chose
--------------------------------------------
Fixed by the paper: one branch per block; convolution, pooling over height, up-sampling in
width, in that order; 256 x 1 x 256 per block; concatenation along channels; no mixing
of channel and height. Not given (the supplement's figure is missing from the seed):
kernel sizes, the number of layers, the pooling type. Our choices, per block k:

1. ``reduce``: 1x1 conv ``C_k -> 256``, BN, ReLU: channel reduction to the output width,
   pixel by pixel, so nothing about rows can reach the channels. Why not a 3x3: a full
   3x3 ``C_k -> 256`` on all four maps costs ~18 GMAC at 512 x 1024 with ResNet-50, close
   to HCM's ~26 GMAC (and the two-stage model runs two compressions); a depthwise 3x3
   after the 1x1 is cheap in MACs (~0.1 G) but memory-bound, and more than doubled the
   module's CPU time (0.3 s -> 0.7 s, one thread). Vertical context is already in the
   features: the encoder's receptive fields span 35 px (block 1) to the whole image.
2. Pooling over height to 1: the *mean* over all rows of the column, per channel
   (adaptive, so any input height works, and deterministic on CUDA). A mean rather than a
   max because the heads must output *where* the boundaries are: the column mean of a
   "below the floor boundary" indicator channel is the fraction of the column that is
   floor, i.e. the boundary's row, whereas a max only says whether floor is present.
3. Up-sampling in width to S with :func:`resize_width_circular` (linear, wrap-around;
   the identity for block 1 at ``step_cols = 4``).

No pre-pooling, no attention, no coordinate channels: output channel j of branch k at
step s depends only on channel j of block k's ``reduce`` map, in the columns next to s,
and not on the order of the rows (``tests/test_model.py`` checks both). With ResNet-50
at 512 x 1024 this costs 4.0 GMAC and 0.99 M parameters (measured numbers in
``benchmarks/results.json``, records ``model_cost/...``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from u2rle.model.backbone import WrapConv2d


def mean_height(x: torch.Tensor) -> torch.Tensor:
    """Mean over height, ``(B, C, h, w) -> (B, C, w)``.

    In bf16 / fp16 this is an average pool over the whole height: the same values as
    ``x.mean(dim=2)`` to the bit (checked in the tests) and ~15x faster on the CPU for
    channels-last tensors, where PyTorch's reduction kernel is slow. fp32 keeps
    ``mean`` (the pool sums in another order: last-bit differences).
    """
    if x.dtype in (torch.bfloat16, torch.float16):
        return F.avg_pool2d(x, (x.shape[2], 1)).squeeze(2)
    return x.mean(dim=2)


def resize_width_circular(x: torch.Tensor, out_w: int) -> torch.Tensor:
    """Resize the width of ``(B, C, h, w)`` or ``(B, C, w)`` to ``out_w``, wrapping around.

    Up-sampling (``out_w = k w``) is linear interpolation with ``align_corners=False``
    sample positions in which column 0's left neighbour is column ``w - 1`` (so the two
    ends interpolate towards each other, not towards a border); down-sampling
    (``w = k out_w``) is an average over groups of ``k`` columns. Only integer factors
    (all ResNet feature widths are W / 2^n). Built from rolls and weighted sums rather
    than ``F.interpolate``, whose CUDA backward is not deterministic.
    """
    w = x.shape[-1]
    if out_w == w:
        return x
    if out_w > w and out_w % w == 0:
        k = out_w // w
        left, right = torch.roll(x, 1, dims=-1), torch.roll(x, -1, dims=-1)  # columns j - 1, j + 1
        phases = []
        for m in range(k):
            # Output column j k + m sits at input position j + p.
            p = (m + 0.5) / k - 0.5
            phases.append(x + p * (x - left) if p < 0 else x + p * (right - x))  # (..., w)
        return torch.stack(phases, dim=-1).flatten(-2)  # (..., w, k) -> (..., out_w)
    if w > out_w and w % out_w == 0:
        return x.unflatten(-1, (out_w, w // out_w)).mean(dim=-1)  # (..., out_w, k) -> (..., out_w)
    raise ValueError(f"cannot resize width {w} to {out_w}: only integer factors are supported")


def resize_height(x: torch.Tensor, out_h: int) -> torch.Tensor:
    """Adaptive average over rows: ``(B, C, h, w) -> (B, C, out_h, w)``.

    Output row i averages input rows ``floor(i h / out_h) .. ceil((i + 1) h / out_h) - 1``
    (``F.adaptive_avg_pool2d``'s bins; rows repeat when ``out_h > h``), written as a
    small matrix product because adaptive pooling's CUDA backward is not deterministic.
    """
    h = x.shape[2]
    if h == out_h:
        return x
    i = torch.arange(out_h, device=x.device)
    start = (i * h) // out_h  # (out_h,)
    stop = ((i + 1) * h + out_h - 1) // out_h  # (out_h,)
    rows = torch.arange(h, device=x.device)
    bins = (rows[None] >= start[:, None]) & (rows[None] < stop[:, None])  # (out_h, h)
    weight = bins.to(x.dtype) / (stop - start).to(x.dtype)[:, None]  # (out_h, h)
    return torch.einsum("oh,bchw->bcow", weight, x)  # (B, C, out_h, w)


# ----------------------------------------------------------------------------- HCM


class ConvCompressH(nn.Sequential):
    """3x3 conv with stride (2, 1) -> BN -> ReLU: ``(B, Cin, h, w) -> (B, Cout, ceil(h/2), w)``."""

    def __init__(self, in_c: int, out_c: int) -> None:
        super().__init__(
            WrapConv2d(in_c, out_c, 3, stride=(2, 1), padding=1),
            nn.BatchNorm2d(out_c),
            nn.ReLU(inplace=True),
        )


class HCMBranch(nn.Module):
    """One HCM block branch: ``(B, c, h, w) -> (B, (c / out_scale) * ref_h, out_w)``.

    Four height-halving convolutions (channels c -> c/2 -> c/2 -> c/4 -> c/out_scale),
    then the height is resized to ``ref_h`` (the height this block reaches for the
    reference input height, 8/4/2/1 at 512 px) and width to ``out_w``, then channel and
    height are reshaped together.
    """

    def __init__(self, in_c: int, out_c: int, ref_h: int) -> None:
        super().__init__()
        self.ref_h = ref_h
        self.layers = nn.Sequential(
            ConvCompressH(in_c, in_c // 2),
            ConvCompressH(in_c // 2, in_c // 2),
            ConvCompressH(in_c // 2, in_c // 4),
            ConvCompressH(in_c // 4, out_c),
        )

    def forward(self, x: torch.Tensor, out_w: int) -> torch.Tensor:
        x = self.layers(x)  # (B, c', ceil(h / 16), w)
        # HorizonNet only runs at 512 x 1024. To keep the reshape below (and the LSTM
        # input size) independent of the input height, resize the compressed height to
        # its 512-input value: average over rows for taller inputs, repeat rows for
        # shorter ones. At the reference height this is the identity.
        if x.shape[2] != self.ref_h:
            x = resize_height(x, self.ref_h)  # (B, c', ref_h, w)
        x = resize_width_circular(x, out_w)  # (B, c', ref_h, out_w)
        return x.reshape(x.shape[0], -1, out_w)  # (B, c' * ref_h, out_w)


class HCM(nn.Module):
    """HorizonNet's height compression module.

    Args:
        in_channels: the four block channel counts (C1..C4).
        ref_height: input image height the per-block output heights are fixed at
            (512 -> 8, 4, 2, 1 rows for blocks 1..4).
        out_scale: channel divisor of each branch (8 in HorizonNet).

    Shapes: four features (see the module docstring) -> ``(B, sum_k C_k / out_scale * h_k, S)``,
    1024 channels with ResNet-50.
    """

    def __init__(self, in_channels: Sequence[int], ref_height: int = 512, out_scale: int = 8) -> None:
        super().__init__()
        if ref_height % 512 != 0:
            raise ValueError(f"hcm_ref_height must be a multiple of 512, got {ref_height}")
        strides = (4, 8, 16, 32)
        # Four stride-2 halvings after the encoder stride s: ref_height / s / 16 rows.
        ref_hs = [ref_height // s // 16 for s in strides]
        self.branches = nn.ModuleList(
            HCMBranch(c, c // out_scale, h) for c, h in zip(in_channels, ref_hs, strict=True)
        )
        self.out_channels = sum(c // out_scale * h for c, h in zip(in_channels, ref_hs, strict=True))

    def forward(self, feats: Sequence[torch.Tensor], out_w: int) -> torch.Tensor:
        out = [b(f, out_w) for b, f in zip(self.branches, feats, strict=True)]  # 4 x (B, C_k * h_k, S)
        return torch.cat(out, dim=1)  # (B, C, S)




# ---------------------------------------------------------------------------- CPHC


class CPHCBranch(nn.Module):
    """One block's branch of the paper's CPHC: ``(B, c, h, w) -> (B, out_c, out_w)``.

    ``reduce`` (1x1 conv c -> out_c, BN, ReLU) -> mean over height -> circular width
    resize (see the module docstring for why these layers).
    """

    def __init__(self, in_c: int, out_c: int) -> None:
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(in_c, out_c, 1, bias=False), nn.BatchNorm2d(out_c), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor, out_w: int) -> torch.Tensor:
        y = self.reduce(x)  # (B, out_c, h, w)
        y = mean_height(y)  # (B, out_c, w): pooling over height, channel by channel
        return resize_width_circular(y, out_w)  # (B, out_c, S)


class CPHC(nn.Module):
    """Channel-Preserving Height Compression as the U2RLE paper describes it.

    Args:
        in_channels: the four block channel counts (C1..C4).
        out_channels: channels per block (256 in the paper, 1024 in all).

    Shapes: four features (see the module docstring) -> ``(B, 4 out_channels, S)``;
    channels ``[k out_channels, (k + 1) out_channels)`` come from block ``k + 1`` alone.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int = 256) -> None:
        super().__init__()
        self.branches = nn.ModuleList(CPHCBranch(c, out_channels) for c in in_channels)
        self.out_channels = out_channels * len(self.branches)

    def forward(self, feats: Sequence[torch.Tensor], out_w: int) -> torch.Tensor:
        out = [b(f, out_w) for b, f in zip(self.branches, feats, strict=True)]  # 4 x (B, out_c, S)
        return torch.cat(out, dim=1)  # (B, 4 out_c, S)


# ----------------------------------------------------------------------- CPHC-attn


class CPHCAttnBranch(nn.Module):
    """One ``cphc-attn`` block branch: ``(B, c, h, w) -> (B, out_c, out_w)``; height pooled, never reshaped.

    1. (block 1 only) 2x1 average pooling in height: halves the cost of step 2 on the
       largest map, where rows are 4 image pixels apart and highly redundant.
    2. ``reduce``: 1x1 conv c -> mid, BN, ReLU. The only per-pixel dense layer; 1x1 keeps
       it cheap on 2-D maps (a 3x3 here would cost 9x more).
    3. ``attn``: 3x3 wrap-padded conv mid -> G logits per pixel (tiny: G outputs) that sees
       the vertical context a boundary needs; softmax over height gives G attention maps
       per column. Each head pools its own mid / G channels (channel j of the pooled map
       is a weighted mean of channel j over the rows of that column).
    4. Max over height of all mid channels, as a second, peak-sensitive summary.
    5. Per head, the attention-weighted mean of the row coordinate (a soft-argmax):
       pooling discards *where* in the column a feature was, which is exactly what the
       heads must output (a boundary latitude), so the attention hands it on explicitly.
       The coordinate is latitude / (pi/2), in [-1, 1], same for every input height.
    6. ``fuse``: 1x1 conv over [attn-pooled mid, max-pooled mid, G coordinates] -> out_c,
       BN, ReLU, on the 1-row map (almost free), then wrap-aware width up-sampling to S.
    """

    def __init__(self, in_c: int, mid_c: int, out_c: int, heads: int, pool_height: int = 1) -> None:
        super().__init__()
        if mid_c % heads != 0:
            raise ValueError(f"cphc_mid_channels ({mid_c}) must be divisible by cphc_heads ({heads})")
        self.heads = heads
        self.pool_height = pool_height
        self.reduce = nn.Sequential(
            nn.Conv2d(in_c, mid_c, 1, bias=False), nn.BatchNorm2d(mid_c), nn.ReLU(inplace=True)
        )
        self.attn = WrapConv2d(mid_c, heads, 3, padding=1)
        self.fuse = nn.Sequential(
            nn.Conv1d(2 * mid_c + heads, out_c, 1, bias=False), nn.BatchNorm1d(out_c), nn.ReLU(inplace=True)
        )
        nn.init.zeros_(self.attn.weight)  # start as plain mean pooling over height
        nn.init.zeros_(self.attn.bias)

    def forward(self, x: torch.Tensor, out_w: int) -> torch.Tensor:
        if self.pool_height > 1:
            x = F.avg_pool2d(x, kernel_size=(self.pool_height, 1))  # (B, c, h / p, w)
        x = self.reduce(x)  # (B, mid, h, w)
        b, c, h, w = x.shape
        # Softmax in float32: bf16 logits would quantise the attention weights.
        a = torch.softmax(self.attn(x).float(), dim=2)  # (B, G, h, w)
        xg = x.reshape(b, self.heads, c // self.heads, h, w)  # (B, G, mid / G, h, w)
        pooled = (xg * a.unsqueeze(2).to(x.dtype)).sum(dim=3).reshape(b, c, w)  # (B, mid, w)
        peak = x.amax(dim=2)  # (B, mid, w)
        # Row centres as latitude / (pi / 2): +1 at the top, -1 at the bottom
        # (u2rle.geometry.row_to_lat's convention, divided by pi / 2).
        rows = 1.0 - 2.0 * (torch.arange(h, device=x.device, dtype=torch.float32) + 0.5) / h  # (h,)
        coord = (a * rows.view(1, 1, h, 1)).sum(dim=2)  # (B, G, w)
        y = torch.cat([pooled, peak, coord.to(pooled.dtype)], dim=1)  # (B, 2 mid + G, w)
        y = self.fuse(y)  # (B, out_c, w)
        return resize_width_circular(y, out_w)  # (B, out_c, S)


class CPHCAttn(nn.Module):
    """Attention height compression (``cphc-attn``, our design; not the paper's CPHC).

    Args:
        in_channels: the four block channel counts (C1..C4).
        out_channels: channels per block (256 in the paper, 1024 in all).
        mid_channels: channels after the 1x1 reduction, before height pooling.
        heads: attention heads over height per block.

    Shapes: four features (see the module docstring) -> ``(B, 4 out_channels, S)``.

    Why this design: like CPHC it pools height per channel instead of folding it into
    channels, but through learned attention: the dense work is one 1x1 reduction to a
    128-channel bottleneck per block (~1.6 GMAC and ~0.8 M parameters at 512 x 1024 with
    ResNet-50, versus ~26 GMAC and ~45 M for HCM); attention chooses the rows that matter
    in each column (the wall boundaries), max-pooling keeps sharp peaks, and a soft-argmax
    row coordinate per head (so the pooled vector does carry one number per head that
    depends on height) restores the vertical position that pooling would otherwise lose.
    """

    def __init__(
        self, in_channels: Sequence[int], out_channels: int = 256, mid_channels: int = 128, heads: int = 4
    ) -> None:
        super().__init__()
        pools = (2, 1, 1, 1)  # 2x1 height pooling on block 1 only (see CPHCBranch)
        self.branches = nn.ModuleList(
            CPHCAttnBranch(c, mid_channels, out_channels, heads, p)
            for c, p in zip(in_channels, pools, strict=True)
        )
        self.out_channels = out_channels * len(self.branches)

    def forward(self, feats: Sequence[torch.Tensor], out_w: int) -> torch.Tensor:
        out = [b(f, out_w) for b, f in zip(self.branches, feats, strict=True)]  # 4 x (B, out_c, S)
        return torch.cat(out, dim=1)  # (B, 4 out_c, S)
