"""Every loss term against a hand computation or an independent implementation on tiny tensors."""

import numpy as np
import pytest
import torch

from camless_wild import losses as L


def ssim_reference(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Independent SSIM map for one channel: explicit 3x3 windows over a reflection-padded image."""
    xp, yp = np.pad(x, 1, mode="reflect"), np.pad(y, 1, mode="reflect")
    out = np.zeros_like(x)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a, b = xp[i : i + 3, j : j + 3].ravel(), yp[i : i + 3, j : j + 3].ravel()
            ma, mb = a.mean(), b.mean()
            va, vb = ((a - ma) ** 2).mean(), ((b - mb) ** 2).mean()
            cov = ((a - ma) * (b - mb)).mean()
            s = ((2 * ma * mb + L.SSIM_C1) * (2 * cov + L.SSIM_C2)) / (
                (ma**2 + mb**2 + L.SSIM_C1) * (va + vb + L.SSIM_C2)
            )
            out[i, j] = np.clip((1 - s) / 2, 0, 1)
    return out


def test_ssim_of_identical_images_is_zero():
    x = torch.rand(2, 3, 7, 9)
    assert L.ssim_dissimilarity(x, x).abs().max().item() < 1e-6
    assert L.photometric_error(x, x).abs().max().item() < 1e-6


def test_constant_images_hand_value():
    # sigma = 0: SSIM = (2ab + C1)/(a^2 + b^2 + C1) = 0.2401/0.4001; pe = 0.85 (1-SSIM)/2 + 0.15 |a-b|
    a, b = torch.full((1, 3, 5, 5), 0.2, dtype=torch.float64), torch.full((1, 3, 5, 5), 0.6, dtype=torch.float64)
    ssim = 0.2401 / 0.4001
    expected = 0.85 * (1 - ssim) / 2 + 0.15 * 0.4
    assert expected == pytest.approx(0.229957, abs=1e-6)
    assert torch.allclose(L.photometric_error(a, b), torch.full((1, 1, 5, 5), expected, dtype=torch.float64), atol=1e-9)


def test_5x5_example_against_reference():
    rng = np.random.default_rng(0)
    x = rng.random((5, 5)).astype(np.float64)
    y = np.clip(x + 0.2 * rng.standard_normal((5, 5)), 0, 1)
    got = L.ssim_dissimilarity(torch.from_numpy(x)[None, None], torch.from_numpy(y)[None, None])[0, 0].numpy()
    assert np.allclose(got, ssim_reference(x, y), atol=1e-10)
    pe = L.photometric_error(torch.from_numpy(x)[None, None], torch.from_numpy(y)[None, None])[0, 0].numpy()
    assert np.allclose(pe, 0.85 * ssim_reference(x, y) + 0.15 * np.abs(x - y), atol=1e-10)


def test_photometric_error_averages_channels():
    x, y = torch.rand(1, 3, 5, 5), torch.rand(1, 3, 5, 5)
    per_channel = [L.photometric_error(x[:, c : c + 1], y[:, c : c + 1]) for c in range(3)]
    assert torch.allclose(L.photometric_error(x, y), sum(per_channel) / 3, atol=1e-6)


def test_automask_picks_identity_where_warp_is_worse():
    reproj = torch.tensor([[[[0.1, 0.5]], [[0.3, 0.6]]]])  # [B=1, S=2, 1, 2]
    identity = torch.tensor([[[[0.2, 0.4]], [[0.25, 0.45]]]])
    min_pe, mask = L.min_reprojection(reproj, identity)
    assert torch.allclose(min_pe, torch.tensor([[[[0.1, 0.5]]]]))
    # pixel 0: warp 0.1 < identity 0.2 -> keep; pixel 1: warp 0.5 > identity 0.4 -> masked
    assert mask.tolist() == [[[[1.0, 0.0]]]]
    _, no_mask = L.min_reprojection(reproj, None)
    assert no_mask.tolist() == [[[[1.0, 1.0]]]]


def test_automask_noise_breaks_ties_only_slightly():
    e = torch.full((1, 2, 50, 50), 0.3)
    g = torch.Generator().manual_seed(0)
    _, mask = L.min_reprojection(e, e.clone(), generator=g)
    frac = mask.mean().item()
    assert 0.2 < frac < 0.8  # ties are broken at random, not all one way


@pytest.mark.parametrize("err", [0.02, 0.1, 0.3])
def test_uncertainty_loss_minimal_at_sqrt_2L(err):
    sigma = torch.linspace(0.05, 1.0, 20001, dtype=torch.float64)
    loss = L.uncertainty_loss(torch.full_like(sigma, err), sigma)
    best = sigma[loss.argmin()].item()
    assert best == pytest.approx(np.sqrt(2 * err), abs=1e-4)
    s = torch.tensor(np.sqrt(2 * err), dtype=torch.float64, requires_grad=True)
    L.uncertainty_loss(torch.tensor(err, dtype=torch.float64), s).backward()
    assert abs(s.grad.item()) < 1e-5
    # hand value at sigma = 1: L/2 + 0 + 1.5
    assert L.uncertainty_loss(torch.tensor(err), torch.tensor(1.0)).item() == pytest.approx(err / 2 + 1.5)


def _ramp(h: int, w: int, quadratic: bool) -> torch.Tensor:
    x = torch.arange(w, dtype=torch.float64)
    row = 1.0 + 0.1 * x + (0.02 * x**2 if quadratic else 0)
    return row.expand(1, 1, h, w).clone()


def test_second_order_term_zero_for_linear_and_positive_for_quadratic():
    img = torch.full((1, 3, 6, 8), 0.5, dtype=torch.float64)
    lin, quad = _ramp(6, 8, False), _ramp(6, 8, True)
    first_lin = L.smoothness_loss(lin, img, second_order=False)
    assert L.smoothness_loss(lin, img, second_order=True).item() == pytest.approx(first_lin.item(), abs=1e-12)
    second_quad = L.smoothness_loss(quad, img, True) - L.smoothness_loss(quad, img, False)
    assert second_quad.item() > 1e-3
    # hand: dxx of d* = 0.04 / mean(d) on the (6 x 6) interior; the other second-order terms are 0; dx terms averaged over 6x7
    assert second_quad.item() == pytest.approx(
        (0.04 / quad.mean()).item(), rel=1e-6
    )  # 1e-7 guard in the mean normalisation


def test_smoothness_hand_computation_and_edge_weights():
    disp = torch.tensor([[[[1.0, 2.0], [3.0, 6.0]]]], dtype=torch.float64)
    img = torch.tensor([[[[0.0, 1.0], [0.0, 0.0]]]], dtype=torch.float64).expand(1, 3, 2, 2)
    d = disp / 3.0  # mean disparity 3
    dx = torch.tensor([abs(d[0, 0, 0, 1] - d[0, 0, 0, 0]) * np.exp(-0.5), abs(d[0, 0, 1, 1] - d[0, 0, 1, 0])]).mean()
    dy = torch.tensor([abs(d[0, 0, 1, 0] - d[0, 0, 0, 0]), abs(d[0, 0, 1, 1] - d[0, 0, 0, 1]) * np.exp(-0.5)]).mean()
    assert L.smoothness_loss(disp, img, second_order=False).item() == pytest.approx(
        (dx + dy).item(), rel=1e-6
    )  # 1e-7 guard in the mean normalisation


def test_smoothness_invariant_to_disparity_scale():
    torch.manual_seed(0)
    disp, img = torch.rand(2, 1, 16, 20) + 0.1, torch.rand(2, 3, 16, 20)
    a = L.smoothness_loss(disp, img)
    b = L.smoothness_loss(disp * 7.3, img)
    assert torch.allclose(a, b, rtol=1e-5)


def _fake_scales(b=2, h=16, w=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(b, 3, h, w, generator=g)
    sources = {k: torch.rand(b, 3, h, w, generator=g) for k in (-1, 1)}
    warped = [{k: torch.rand(b, 3, h, w, generator=g) for k in (-1, 1)} for _ in range(4)]
    disps = [torch.rand(b, 1, h // 2**s, w // 2**s, generator=g) for s in range(4)]
    uncs = [0.1 + 0.8 * torch.rand(b, 1, h // 2**s, w // 2**s, generator=g) for s in range(4)]
    return target, sources, warped, disps, uncs


def test_total_loss_without_uncertainty_and_automask_is_the_plain_formula():
    target, sources, warped, disps, uncs = _fake_scales()
    opts = L.LossOptions(automask=False)
    out = L.total_loss(target, sources, warped, disps, [None] * 4, opts)
    expected = 0
    for s in range(4):
        pe = torch.cat([L.photometric_error(warped[s][k], target) for k in (-1, 1)], 1).min(1, keepdim=True).values
        img = torch.nn.functional.interpolate(target, size=disps[s].shape[-2:], mode="area")
        expected = expected + pe.mean() + 1e-3 / 2**s * L.smoothness_loss(disps[s], img)
    assert torch.allclose(out.total, expected / 4, atol=1e-6)
    assert len(out.per_scale) == 4 and set(out.per_scale[0]) >= {"photometric", "smoothness", "total"}
    assert torch.allclose(sum(p["total"] for p in out.per_scale) / 4, out.total)


def test_total_loss_switches_change_the_value():
    target, sources, warped, disps, uncs = _fake_scales()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    full = L.total_loss(target, sources, warped, disps, uncs, L.LossOptions(), g()).total
    no_unc = L.total_loss(target, sources, warped, disps, [None] * 4, L.LossOptions(), g()).total
    no_mask = L.total_loss(target, sources, warped, disps, uncs, L.LossOptions(automask=False), g()).total
    no_second = L.total_loss(target, sources, warped, disps, uncs, L.LossOptions(second_order=False), g()).total
    assert len({round(v.item(), 8) for v in (full, no_unc, no_mask, no_second)}) == 4
    # with uncertainty the photometric term at scale 0 is mean(mu * L*) with Sigma at full size
    out = L.total_loss(target, sources, warped, disps, uncs, L.LossOptions(), g())
    reproj = torch.cat([L.photometric_error(warped[0][k], target) for k in (-1, 1)], 1)
    ident = torch.cat([L.photometric_error(sources[k], target) for k in (-1, 1)], 1)
    min_pe, mask = L.min_reprojection(reproj, ident, generator=g())
    expected = (mask * L.uncertainty_loss(min_pe, uncs[0])).mean()
    assert torch.allclose(out.per_scale[0]["photometric"], expected, atol=1e-6)
