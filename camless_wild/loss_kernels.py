"""The fast kernels of the photometric error (losses.py holds the formulas): the 3x3 box mean as two separable sums,
SSIM's window statistics shared by every comparison with one target, and the photometric error as one autograd
Function with a hand-written backward. Each is tested against the plain formula (tests/test_losses.py);
`--kernels reference` trains with the formulas instead."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from camless_wild.options import PHOTOMETRIC_ALPHA as ALPHA
from camless_wild.options import SSIM_C1, SSIM_C2

# torch's own adjoint of reflection padding is an internal op (aten); where a torch lacks it, the plain one below
_ATEN_REFLECTION_PAD_BACKWARD = getattr(torch.ops.aten, "reflection_pad2d_backward", None)


def reflection_pad1_adjoint_plain(g: torch.Tensor) -> torch.Tensor:
    """[..., H+2, W+2] -> [..., H, W]: the transpose of F.pad(x, (1, 1, 1, 1), mode="reflect"). The padded border
    row 0 is a copy of row 1 of x (padded row 2) and row H+1 of row H-2 (padded row H-1); likewise the columns."""
    d = g.clone()
    d[..., :, 2] += d[..., :, 0]
    d[..., :, -3] += d[..., :, -1]
    d[..., 2, :] += d[..., 0, :]
    d[..., -3, :] += d[..., -1, :]
    return d[..., 1:-1, 1:-1]


def reflection_pad1_adjoint(g: torch.Tensor) -> torch.Tensor:
    """reflection_pad1_adjoint_plain, by torch's kernel where this torch has it."""
    if _ATEN_REFLECTION_PAD_BACKWARD is not None:
        try:
            shape = (*g.shape[:-2], g.shape[-2] - 2, g.shape[-1] - 2)
            return _ATEN_REFLECTION_PAD_BACKWARD(g, g.new_empty(shape), [1, 1, 1, 1])
        except (RuntimeError, TypeError):  # a torch whose internal op changed its signature
            pass
    return reflection_pad1_adjoint_plain(g)


def _box_sum3(x: torch.Tensor) -> torch.Tensor:
    # (a + b) + c as two passes into one new tensor per direction (a fresh 3 MB tensor costs more than the additions)
    s = x[..., :, :-2] + x[..., :, 1:-1]
    s += x[..., :, 2:]
    v = s[..., :-2, :] + s[..., 1:-1, :]
    v += s[..., 2:, :]
    return v


def _box_sum3_adjoint(g: torch.Tensor) -> torch.Tensor:
    """[..., H, W] -> [..., H+2, W+2]: the transpose of `_box_sum3` (the box sum of g zero-padded by 2; the filter is
    symmetric)."""
    return _box_sum3(F.pad(g, (2, 2, 2, 2)))


class _BoxMean3(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return _box_sum3(x).div_(9)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return _box_sum3_adjoint(grad).div_(9)


def box_mean3(x: torch.Tensor) -> torch.Tensor:
    """3x3 box mean without padding: [B,C,H+2,W+2] -> [B,C,H,W]; avg_pool2d(x, 3, 1) as two separable sums.

    Equals avg_pool2d up to the order of the nine additions (float rounding); 3-4x faster on the CPU, backward too.
    """
    return _BoxMean3.apply(x)


@dataclass
class WindowStats:
    """What SSIM needs of one image, computed once and shared by every comparison against it (the target):
    the reflection-padded image [B,C,H+2,W+2], its 3x3 means and variances [B,C,H,W], and the two denominator
    terms that depend on it alone, mu^2 + C1 and sigma + C2."""

    padded: torch.Tensor
    mu: torch.Tensor
    sigma: torch.Tensor
    mu2_c1: torch.Tensor
    sigma_c2: torch.Tensor


def window_stats(y: torch.Tensor) -> WindowStats:
    """[B,C,H,W] -> the 3x3-window statistics of y (reflection padding)."""
    yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu = box_mean3(yp)
    sigma = box_mean3(yp * yp) - mu * mu
    return WindowStats(yp, mu, sigma, mu * mu + SSIM_C1, sigma + SSIM_C2)


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor | WindowStats) -> torch.Tensor:
    """(1 - SSIM)/2 per pixel and channel [B,C,H,W], 3x3 windows, reflection padding, clamped to [0, 1].

    y may be given as its `window_stats`, so that a target compared with many images is pooled once.
    """
    ys = y if isinstance(y, WindowStats) else window_stats(y)
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    mu_x = box_mean3(xp)
    mu_x2, mu_y2, mu_xy = mu_x * mu_x, ys.mu * ys.mu, mu_x * ys.mu
    sigma_x = box_mean3(xp * xp) - mu_x2
    sigma_xy = box_mean3(xp * ys.padded) - mu_xy
    num = (2 * mu_xy + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x2 + mu_y2 + SSIM_C1) * (sigma_x + ys.sigma + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error_plain(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA, target_stats: WindowStats | None = None
) -> torch.Tensor:
    """The formula as written (autograd through every step); `photometric_error` computes the same faster."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    ssim = ssim_dissimilarity(pred, target if target_stats is None else target_stats).mean(1, keepdim=True)
    return alpha * ssim + (1 - alpha) * l1


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA, target_stats: WindowStats | None = None
) -> torch.Tensor:
    """pe = alpha (1-SSIM)/2 + (1-alpha) |a-b|, both averaged over channels: [B,C,H,W] -> [B,1,H,W].

    target_stats: `window_stats(target)` when the caller compares many images with one target.
    The fast path passes a gradient to pred only (the target is a frame) and needs pred and target of one shape and
    dtype; anything else (a target or its stats that require grad, broadcasting, mixed dtypes) takes the plain formula.
    """
    stats_need_grad = target_stats is not None and (target_stats.padded.requires_grad or target_stats.mu.requires_grad)
    if target.requires_grad or stats_need_grad or pred.shape != target.shape or pred.dtype != target.dtype:
        return photometric_error_plain(pred, target, alpha, target_stats)
    stats = window_stats(target) if target_stats is None else target_stats
    return _PhotometricError.apply(pred, target, stats, alpha)


class _PhotometricError(torch.autograd.Function):
    """photometric_error_plain with a hand-written backward and in-place arithmetic on its own temporaries: ~1.7x
    faster forward and backward (each op of autograd's version writes a fresh full-size tensor).

    With the window means mx, my, E[x^2], E[xy] (my, E[y^2] fixed) and
    A1 = 2 mx my + C1, A2 = 2 (E[xy] - mx my) + C2, B1 = mx^2 + my^2 + C1, B2 = E[x^2] - mx^2 + sy + C2,
    ssim = A1 A2 / (B1 B2) =: A1 A2 / D, the partial derivatives are
    d ssim/d mx = 2 (my (A2 - A1) - mx ssim (B2 - B1))/D, d ssim/d E[xy] = 2 A1/D, d ssim/d E[x^2] = -ssim/B2;
    each goes back through its 3x3 window mean (the box mean of the zero-padded gradient), E[x^2] and E[xy] times
    2 x and y, and the reflection padding.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, target: torch.Tensor, stats: WindowStats, alpha: float) -> torch.Tensor:
        xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
        yp, my = stats.padded, stats.mu
        mx = _box_sum3(xp).div_(9)
        t = xp * xp
        b2 = _box_sum3(t).mul_(1 / 9)  # E[x^2], becomes B2
        torch.mul(xp, yp, out=t)
        a2 = _box_sum3(t).mul_(2 / 9)  # 2 E[xy], becomes A2
        del t
        mxmy = mx * my
        a1 = torch.mul(mxmy, 2).add_(SSIM_C1)
        a2.sub_(mxmy, alpha=2).add_(SSIM_C2)
        del mxmy
        mx2 = mx * mx
        b1 = torch.add(mx2, stats.mu2_c1)
        b2.sub_(mx2).add_(stats.sigma_c2)
        del mx2
        d = b1 * b2
        ssim = torch.mul(a1, a2).div_(d)
        dis = torch.mul(ssim, -0.5).add_(0.5).clamp_(0, 1)
        diff = x - target
        pe = dis.mean(1, keepdim=True).mul_(alpha)
        pe.add_(diff.abs().mean(1, keepdim=True), alpha=1 - alpha)
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(x, target, xp, yp, my, mx, a1, a2, b1, b2, d, ssim, diff)
            ctx.alpha, ctx.stats = alpha, stats
        return pe

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        x, target, xp, yp, my, mx, a1, a2, b1, b2, d, ssim, diff = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: the plain formula's gradient, which has derivatives of its own
            pe = photometric_error_plain(x, target, ctx.alpha, ctx.stats)
            return torch.autograd.grad(pe, x, g, create_graph=True)[0], None, None, None
        c, alpha = mx.shape[1], ctx.alpha
        # 2 dL/d ssim: the channel mean, the clamp to [0, 1] (it passes where 0 <= (1 - ssim)/2 <= 1) and -1/2
        gs2 = torch.where(ssim.abs() <= 1, g * (-alpha / c), 0.0)
        w = torch.sub(b2, b1).mul_(mx).mul_(ssim)  # mx ssim (B2 - B1)
        g_mx = torch.sub(a2, a1).mul_(my).sub_(w).div_(d).mul_(gs2)
        del w
        g_exx = torch.div(ssim, b2).mul_(gs2).mul_(-0.5)
        g_exy = torch.div(a1, d).mul_(gs2)
        del gs2
        dxp = _box_sum3_adjoint(g_mx)
        del g_mx
        dxp.addcmul_(xp, _box_sum3_adjoint(g_exx), value=2)
        del g_exx
        dxp.addcmul_(yp, _box_sum3_adjoint(g_exy)).div_(9)
        del g_exy
        dx = reflection_pad1_adjoint(dxp)
        dx.add_(torch.sign(diff).mul_(g), alpha=(1 - alpha) / c)
        return dx, None, None, None
