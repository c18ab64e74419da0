"""A stride-1 "same" convolution as two matrix products, for the inputs of few pixels where oneDNN is slow on the CPU.

On a 2x6 feature map (ResNet's last stage at 192x64) oneDNN spends most of a 512x512x3x3 convolution's backward in
reordering its 9.4 MB weight and weight gradient between its blocked layout and torch's; the products themselves are
small. Here the input is unfolded (im2col) in NHWC order, so that a channels_last weight is the matrix [O, k*k*C]
without a copy, and forward, input gradient and weight gradient are one product each: forward + backward in 0.46-0.59
of oneDNN's time at 48 rows on 2 cores (benchmarks/matmul_conv.py). `Conv2d` takes this path only where it measured
faster: on the CPU, with autograd recording (training), outside autocast and tracing, where the weight outweighs the
unfolded input (OUT_PER_ROW), the rows are few (ROWS_MAX) and the weight is not tiny (WEIGHT_MIN). Its results equal oneDNN's to float rounding
(tests/test_networks.py); `--kernels reference` turns it off."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

# where the products beat oneDNN on 2 cores (benchmarks/matmul_conv.py, BENCHMARKS.md): the weight (O*k*k*C) at least
# OUT_PER_ROW times the unfolded input (rows*k*k*C, rows = B*H*W output pixels), i.e. O >= 2 rows, and a weight of at least
# WEIGHT_MIN elements (below it the unfold's own cost dominates: a 64x32x3x3 kernel at 48 rows is 1.2x slower as products)
OUT_PER_ROW = 2
WEIGHT_MIN = 1 << 16
# and at most ROWS_MAX rows: at 192 and 240 rows the products were 1.08-1.12x oneDNN's time even where O >= 2 rows
# (32->512 at 192x64 batch 4, 512->512 at 640x192 batch 2), and the 640x192 step 3.3 % slower with them (3.235 s against
# 3.130 s oneDNN only, benchmarks/matmul_conv.py --size 640x192 --batch 2, 2026-12-22)
ROWS_MAX = 64


def cpu_autocast_enabled() -> bool:
    """Whether autocast is on for the CPU (torch >= 2.4 takes the device; older torches have their own function)."""
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4: is_autocast_enabled() takes no device
        return torch.is_autocast_cpu_enabled()


def _unfold(x: torch.Tensor, k: int) -> torch.Tensor:
    """NHWC [B, H, W, C] -> [B*H*W, k*k*C], the zero-padded k x k neighbourhood of each pixel (row-major taps)."""
    b, h, w, c = x.shape
    p = k // 2
    xp = F.pad(x, (0, 0, p, p, p, p))
    taps = [xp[:, i : i + h, j : j + w, :] for i in range(k) for j in range(k)]
    return torch.stack(taps, dim=3).reshape(b * h * w, k * k * c)


def _fold(cols: torch.Tensor, shape: tuple[int, int, int, int], k: int) -> torch.Tensor:
    """The adjoint of `_unfold`: [B*H*W, k*k*C] -> NHWC [B, H, W, C], each tap's gradient added back where it read."""
    b, h, w, c = shape
    p = k // 2
    g = cols.view(b, h, w, k * k, c)
    out = cols.new_zeros(b, h + 2 * p, w + 2 * p, c)
    for t in range(k * k):
        i, j = divmod(t, k)
        out[:, i : i + h, j : j + w, :] += g[:, :, :, t, :]
    return out[:, p : p + h, p : p + w, :]


def _as_matrix(weight: torch.Tensor) -> torch.Tensor:
    """[O, C, k, k] -> [O, k*k*C] in the taps' order of `_unfold` (a view when the weight is channels_last)."""
    return weight.permute(0, 2, 3, 1).reshape(weight.shape[0], -1)


def _nhwc(t: torch.Tensor) -> bool:
    return t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous()


def _like(t: torch.Tensor, nhwc: bool) -> torch.Tensor:
    """t (NCHW-shaped, NHWC in memory) in the memory format of the tensor it stands for (a copy only for NCHW)."""
    return t.contiguous(memory_format=torch.channels_last if nhwc else torch.contiguous_format)


class MatmulConv2dFunction(torch.autograd.Function):
    """conv2d(x, weight, bias, stride=1, padding=k//2) for an odd square kernel k, groups 1; shapes as F.conv2d."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        b, _, h, w = x.shape
        k = weight.shape[-1]
        cols = _unfold(x.permute(0, 2, 3, 1), k)
        wm = _as_matrix(weight)
        out = torch.addmm(bias, cols, wm.t()) if bias is not None else cols @ wm.t()
        ctx.save_for_backward(cols, weight)
        ctx.shape, ctx.x_nhwc, ctx.has_bias = (b, h, w, x.shape[1]), _nhwc(x), bias is not None
        return _like(out.view(b, h, w, -1).permute(0, 3, 1, 2), ctx.x_nhwc)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        cols, weight = ctx.saved_tensors
        b, h, w, c = ctx.shape
        g = grad.permute(0, 2, 3, 1).reshape(b * h * w, -1)
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = _like(_fold(g @ _as_matrix(weight), ctx.shape, weight.shape[-1]).permute(0, 3, 1, 2), ctx.x_nhwc)
        if ctx.needs_input_grad[1]:
            k = weight.shape[-1]
            gw = _like((g.t() @ cols).view(weight.shape[0], k, k, c).permute(0, 3, 1, 2), _nhwc(weight))
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = g.sum(0)
        return gx, gw, gb


class Conv2d(nn.Conv2d):
    """nn.Conv2d (the same parameters, state dict and initialisation) that takes MatmulConv2dFunction for training steps
    on small inputs, where the layer is a stride-1 "same" convolution with an odd square kernel and one group.
    `matmul` False (set by the model's `kernels`) keeps oneDNN everywhere."""

    matmul: bool = True

    def computable(self) -> bool:
        """Whether MatmulConv2dFunction computes this layer (a stride-1 "same" convolution, odd square kernel, 1 group)."""
        k = self.kernel_size
        return (
            k[0] == k[1]
            and k[0] % 2 == 1
            and self.stride == (1, 1)
            and self.dilation == (1, 1)
            and self.groups == 1
            and self.padding == (k[0] // 2, k[0] // 2)
            and self.padding_mode == "zeros"
        )

    def faster(self, shape: tuple[int, ...]) -> bool:
        """Whether the products measured faster for an input of this shape [B, C, H, W] (OUT_PER_ROW, WEIGHT_MIN,
        ROWS_MAX)."""
        rows = shape[0] * shape[2] * shape[3]
        few = rows <= ROWS_MAX and rows * OUT_PER_ROW <= self.out_channels
        return few and self.weight.numel() >= WEIGHT_MIN and self.computable()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            self.matmul
            and x.dim() == 4
            and x.device.type == "cpu"
            and torch.is_grad_enabled()
            and not torch.jit.is_tracing()
            and not torch.jit.is_scripting()
            and not cpu_autocast_enabled()
            and self.faster(x.shape)
        ):
            return MatmulConv2dFunction.apply(x, self.weight, self.bias)
        return super().forward(x)


def set_matmul(module: nn.Module, on: bool) -> None:
    """Turn the matrix-product path of every `Conv2d` in module on or off."""
    for m in module.modules():
        if isinstance(m, Conv2d):
            m.matmul = on
