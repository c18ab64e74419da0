"""Self-supervised losses of CamLessMonoDepth (docs/method.md section 3), as formulas: the photometric error (monodepth2's
SSIM with avg_pool2d, and L1), the minimum reprojection and auto-mask, the uncertainty loss, the smoothness loss and the
multi-scale total. `total_loss(kernels="fast")` computes the photometric error with loss_kernels.py instead."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from camless_wild import loss_kernels
from camless_wild.options import KERNELS, PHOTOMETRIC_ALPHA, SIGMA_MIN, SSIM_C1, SSIM_C2, LossOptions

ALPHA = PHOTOMETRIC_ALPHA
AUTOMASK_NOISE = 1e-5


def ssim_reference(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM)/2 per pixel and channel [B,C,H,W] as monodepth2 writes it: reflection padding, five avg_pool2d 3x3
    window means, clamped to [0, 1]."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error_reference(pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA) -> torch.Tensor:
    """pe = alpha (1-SSIM)/2 + (1-alpha) |a-b|, both averaged over channels: [B,C,H,W] -> [B,1,H,W] (monodepth2)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return alpha * ssim_reference(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


photometric_error = loss_kernels.photometric_error  # the fast one, for callers outside training (tests, benchmarks)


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
    kernels: str = "fast",
    valid: torch.Tensor | None = None,
) -> LossOutput:
    """Multi-scale total: per scale s, mean(mu * L_p*) + (lambda / 2^s) L_s; summed and divided by the number of scales.

    target [B,3,H,W] (un-augmented I_t); sources {offset: [B,3,H,W]}; warped[s] {offset: I_{s->t} at full size}
    from the disparity of scale s upsampled to the input size; disps[s] [B,1,h_s,w_s] at the decoder's own size;
    uncertainties[s] likewise, or None (no uncertainty weighting at that scale). kernels: fast (loss_kernels.py) or
    reference (the formulas above). valid [B,1,H,W]: 0 where the video never moves (a bonnet, an overlay:
    static_mask.py), kept out of the photometric term as the auto-mask keeps its pixels out (the mean is still over all
    pixels, as monodepth2's).
    """
    if kernels not in KERNELS:
        raise ValueError(f"kernels must be one of {', '.join(KERNELS)}, not {kernels}")
    if kernels == "fast":
        stats = loss_kernels.window_stats(target)  # the target's SSIM statistics, shared by every comparison below

        def pe(x: torch.Tensor) -> torch.Tensor:
            return loss_kernels.photometric_error(x, target, target_stats=stats)
    else:

        def pe(x: torch.Tensor) -> torch.Tensor:
            return photometric_error_reference(x, target)

    identity = None
    if options.automask:
        identity = torch.cat([pe(sources[k]) for k in sorted(sources)], 1)
    per_scale = []
    total = target.new_zeros(())
    n = len(disps)
    for s in range(n):
        reproj = torch.cat([pe(warped[s][k]) for k in sorted(warped[s])], 1)
        min_pe, mask = min_reprojection(reproj, identity, generator=generator)
        sigma = uncertainties[s]
        if sigma is not None:
            if sigma.shape[-2:] != target.shape[-2:]:
                sigma = F.interpolate(sigma, size=target.shape[-2:], mode="bilinear", align_corners=False)
            pix = uncertainty_loss(min_pe, sigma, options.sigma_min)
        else:
            pix = min_pe
        photo = (mask * pix if valid is None else mask * valid * pix).mean()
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
