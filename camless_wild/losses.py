"""Self-supervised losses of CamLessMonoDepth (METHOD.md section 3)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from camless_wild.options import SIGMA_MIN, LossOptions

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
ALPHA = 0.85
AUTOMASK_NOISE = 1e-5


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
        dx = torch.ops.aten.reflection_pad2d_backward(dxp, diff, [1, 1, 1, 1])
        dx.add_(torch.sign(diff).mul_(g), alpha=(1 - alpha) / c)
        return dx, None, None, None


def min_reprojection(
    reprojection: torch.Tensor,
    identity: torch.Tensor | None = None,
    noise: float = AUTOMASK_NOISE,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over sources and the auto-mask.

    reprojection [B,S,H,W]: pe(I_t, I_{s->t}); identity [B,S,H,W]: pe(I_t, I_s) or None (no auto-mask).
    Returns (min_s pe(I_t, I_{s->t}) [B,1,H,W], mask mu [B,1,H,W] as float, 1 where the warp beats identity).
    Noise of std `noise` is added to the identity errors only, to break ties.
    """
    min_reproj = reprojection.min(1, keepdim=True).values
    if identity is None:
        return min_reproj, torch.ones_like(min_reproj)
    ident = identity + noise * torch.randn(
        identity.shape, generator=generator, device=identity.device, dtype=identity.dtype
    )
    min_ident = ident.min(1, keepdim=True).values
    return min_reproj, (min_ident > min_reproj).to(min_reproj.dtype)


def uncertainty_loss(min_pe: torch.Tensor, sigma: torch.Tensor, sigma_min: float = SIGMA_MIN) -> torch.Tensor:
    """Eq. 3: L* = L/(2 Sigma^2) + 0.5 log(Sigma) + 1.5, per pixel; minimal at Sigma = sqrt(2 L)."""
    s = sigma.clamp_min(sigma_min)
    return min_pe / (2 * s * s) + 0.5 * torch.log(s) + 1.5


def _dx(t: torch.Tensor) -> torch.Tensor:
    return t[..., :, 1:] - t[..., :, :-1]


def _dy(t: torch.Tensor) -> torch.Tensor:
    return t[..., 1:, :] - t[..., :-1, :]


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor, second_order: bool = True) -> torch.Tensor:
    """Eq. 5 on mean-normalised disparity, edge-aware with exp(-0.5 |grad I|) (image gradients averaged over channels).

    disp [B,1,H,W], image [B,3,H,W] at the same size. First order: dx, dy; second order: dxx, dxy, dyx, dyy.
    Each term is averaged over its own valid pixels and the terms are summed. Returns a scalar.
    """
    d = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    terms = []
    gx, gy = _dx(image), _dy(image)
    dd = [(_dx(d), gx), (_dy(d), gy)]
    if second_order:
        dd += [(_dx(_dx(d)), _dx(gx)), (_dy(_dx(d)), _dy(gx)), (_dx(_dy(d)), _dx(gy)), (_dy(_dy(d)), _dy(gy))]
    for dgrad, igrad in dd:
        if dgrad.numel() == 0:  # images too small for this difference
            continue
        w = torch.exp(-0.5 * igrad.abs().mean(1, keepdim=True))
        terms.append((dgrad.abs() * w).mean())
    return torch.stack(terms).sum()


@dataclass
class LossOutput:
    total: torch.Tensor
    per_scale: list[dict[str, torch.Tensor]]


def total_loss(
    target: torch.Tensor,
    sources: dict[int, torch.Tensor],
    warped: list[dict[int, torch.Tensor]],
    disps: list[torch.Tensor],
    uncertainties: list[torch.Tensor | None],
    options: LossOptions = LossOptions(),
    generator: torch.Generator | None = None,
) -> LossOutput:
    """Multi-scale total: per scale s, mean(mu * L_p*) + (lambda / 2^s) L_s; summed and divided by the number of scales.

    target [B,3,H,W] (un-augmented I_t); sources {offset: [B,3,H,W]}; warped[s] {offset: I_{s->t} at full size}
    from the disparity of scale s upsampled to the input size; disps[s] [B,1,h_s,w_s] at the decoder's own size;
    uncertainties[s] likewise, or None (no uncertainty weighting at that scale).
    """
    stats = window_stats(target)  # the target's SSIM statistics, shared by every comparison below
    identity = None
    if options.automask:
        identity = torch.cat([photometric_error(sources[k], target, target_stats=stats) for k in sorted(sources)], 1)
    per_scale = []
    total = target.new_zeros(())
    n = len(disps)
    for s in range(n):
        reproj = torch.cat([photometric_error(warped[s][k], target, target_stats=stats) for k in sorted(warped[s])], 1)
        min_pe, mask = min_reprojection(reproj, identity, generator=generator)
        sigma = uncertainties[s]
        if sigma is not None:
            if sigma.shape[-2:] != target.shape[-2:]:
                sigma = F.interpolate(sigma, size=target.shape[-2:], mode="bilinear", align_corners=False)
            pix = uncertainty_loss(min_pe, sigma, options.sigma_min)
        else:
            pix = min_pe
        photo = (mask * pix).mean()
        disp = disps[s]
        img = (
            target if disp.shape[-2:] == target.shape[-2:] else F.interpolate(target, size=disp.shape[-2:], mode="area")
        )
        smooth = smoothness_loss(disp, img, options.second_order)
        weight = options.smoothness_weight / (2**s)
        scale_total = photo + weight * smooth
        per_scale.append(
            {
                "photometric": photo.detach(),
                "smoothness": smooth.detach(),
                "total": scale_total.detach(),
                "automask_fraction": mask.mean().detach(),
            }
        )
        total = total + scale_total
    return LossOutput(total=total / n, per_scale=per_scale)
