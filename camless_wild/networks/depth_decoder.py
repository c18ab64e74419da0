"""Depth decoder of the supplement: ESPCN (sub-pixel) upsampling with ICNR init, disparity + uncertainty at 4 scales."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from camless_wild.networks.matmul_conv import Conv2d
from camless_wild.options import UPSAMPLES

DECODER_CHANNELS = [16, 32, 64, 128, 256]  # ch_i for levels i = 1..5
OUTPUT_LEVELS = (4, 3, 2, 1)  # decoder levels with a disp_uncert head: scales 1/8, 1/4, 1/2, 1


def conv(in_ch: int, out_ch: int, k: int = 3) -> nn.Conv2d:
    return Conv2d(in_ch, out_ch, k, padding=k // 2)


def icnr_(weight: torch.Tensor, scale: int = 2, init=nn.init.kaiming_normal_) -> torch.Tensor:
    """ICNR (Aitken et al. 2017): draw a kernel for out/scale^2 channels and repeat each output kernel
    scale^2 times in PixelShuffle's channel order (c*r^2 + k), so conv + PixelShuffle = conv + nearest upsampling."""
    out_ch, in_ch, kh, kw = weight.shape
    sub = torch.empty(out_ch // scale**2, in_ch, kh, kw)
    init(sub)
    with torch.no_grad():
        weight.copy_(sub.repeat_interleave(scale**2, dim=0))
    return weight


class ESPCNUpsample(nn.Module):
    """s1conv 5x5 64 (ReLU) -> s2conv 3x3 32 (ReLU) -> upconv 3x3 4*ch (ReLU, ICNR) -> PixelShuffle(2)."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.s1conv = conv(in_ch, 64, 5)
        self.s2conv = conv(64, 32, 3)
        self.upconv = conv(32, 4 * out_ch, 3)
        icnr_(self.upconv.weight)
        with torch.no_grad():  # the bias must repeat like the kernel for the nearest-neighbour equivalence
            b = torch.empty(out_ch).uniform_(-0.01, 0.01)
            self.upconv.bias.copy_(b.repeat_interleave(4))
        self.shuffle = nn.PixelShuffle(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.s1conv(x))
        x = F.relu(self.s2conv(x))
        return self.shuffle(F.relu(self.upconv(x)))


class NearestUpsample(nn.Module):
    """Ablation: monodepth2's nearest-neighbour x2 upsampling (no learned layers)."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        assert in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="nearest")


class _DenseGrad(torch.autograd.Function):
    """Identity whose backward makes the gradient dense in the input's memory format.

    The gradient torch.cat passes back to each input is a channel slice of the concatenation's gradient; the upsampling
    backward on such a strided view takes a slow path (R18 decoder: 19 -> 7.5 ms a step with this), bit-identical.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.channels_last = x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad.contiguous(memory_format=torch.channels_last if ctx.channels_last else torch.contiguous_format)


def _dense_grad(x: torch.Tensor) -> torch.Tensor:
    if x.requires_grad and torch.is_grad_enabled() and not torch.jit.is_tracing():  # a trace cannot hold a Python op
        return _DenseGrad.apply(x)
    return x


class DepthDecoder(nn.Module):
    """features (5 levels) -> {"disp": [4 tensors], "uncertainty": [4 tensors] or None}, finest scale first.

    Level i = 5..1: dconv_i 3x3 (ELU) -> upsample (ESPCN or nearest) -> concat econv_{i-1} -> iconv_i 3x3 (ELU);
    disp_uncert_i 3x3 -> sigmoid at levels 4..1. Output s in 0..3 has size input/2^s.
    """

    def __init__(
        self, num_ch_enc: list[int], upsample: str = "espcn", uncertainty: bool = True, init_disp: float | None = None
    ):
        super().__init__()
        if upsample not in UPSAMPLES:
            raise ValueError(f"upsample must be one of {', '.join(UPSAMPLES)}, not {upsample}")
        self.upsample_mode = upsample
        self.dense_grad = True  # the concatenation's gradient made dense (_DenseGrad); False: autograd's own
        self.uncertainty = uncertainty
        up_cls = ESPCNUpsample if upsample == "espcn" else NearestUpsample
        self.dconv = nn.ModuleDict()
        self.up = nn.ModuleDict()
        self.iconv = nn.ModuleDict()
        self.head = nn.ModuleDict()
        n_out = 2 if uncertainty else 1
        for i in range(5, 0, -1):
            ch = DECODER_CHANNELS[i - 1]
            in_ch = num_ch_enc[4] if i == 5 else DECODER_CHANNELS[i]
            self.dconv[str(i)] = conv(in_ch, ch, 3)
            self.up[str(i)] = up_cls(ch, ch)
            skip = num_ch_enc[i - 2] if i > 1 else 0
            self.iconv[str(i)] = conv(ch + skip, ch, 3)
            if i in OUTPUT_LEVELS:
                self.head[str(i)] = conv(ch, n_out, 3)
                if init_disp is not None:  # start at a chosen depth instead of sigmoid(0) = mid-range disparity
                    with torch.no_grad():
                        self.head[str(i)].bias[0] = float(torch.logit(torch.tensor(init_disp)))

    def forward(self, features: list[torch.Tensor]) -> dict[str, list[torch.Tensor] | None]:
        x = features[4]
        disps: dict[int, torch.Tensor] = {}
        uncerts: dict[int, torch.Tensor] = {}
        for i in range(5, 0, -1):
            x = F.elu(self.dconv[str(i)](x))
            x = self.up[str(i)](x)
            if i > 1:
                x = torch.cat([_dense_grad(x) if self.dense_grad else x, features[i - 2]], 1)
            x = F.elu(self.iconv[str(i)](x))
            if i in OUTPUT_LEVELS:
                out = torch.sigmoid(self.head[str(i)](x))
                disps[i - 1] = out[:, :1]
                if self.uncertainty:
                    uncerts[i - 1] = out[:, 1:2]
        scales = sorted(disps)
        return {
            "disp": [disps[s] for s in scales],
            "uncertainty": [uncerts[s] for s in scales] if self.uncertainty else None,
        }
