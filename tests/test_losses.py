"""Every loss term against a hand computation or an independent implementation on tiny tensors."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from camless_wild import loss_kernels as K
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
            s = ((2 * ma * mb + K.SSIM_C1) * (2 * cov + K.SSIM_C2)) / (
                (ma**2 + mb**2 + K.SSIM_C1) * (va + vb + K.SSIM_C2)
            )
            out[i, j] = np.clip((1 - s) / 2, 0, 1)
    return out


def test_ssim_of_identical_images_is_zero():
    x = torch.rand(2, 3, 7, 9)
    assert K.ssim_dissimilarity(x, x).abs().max().item() < 1e-6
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
    got = K.ssim_dissimilarity(torch.from_numpy(x)[None, None], torch.from_numpy(y)[None, None])[0, 0].numpy()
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


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-13), (torch.float32, 1e-6)])
def test_box_mean3_equals_avg_pool_forward_and_backward(dtype, tol):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 19, 33, generator=g, dtype=dtype, requires_grad=True)
    up = torch.rand(2, 3, 17, 31, generator=g, dtype=dtype)
    ours, ref = K.box_mean3(x), F.avg_pool2d(x, 3, 1)
    assert (ours - ref).abs().max().item() <= tol * ref.abs().max().item()
    (g_ours,) = torch.autograd.grad(ours, x, up)
    (g_ref,) = torch.autograd.grad(ref, x, up)
    assert (g_ours - g_ref).abs().max().item() <= tol * g_ref.abs().max().item()
    # by hand: the corner pixel is in one window only, the centre of a 5x5 image in nine
    one = torch.ones(1, 1, 5, 5, dtype=dtype, requires_grad=True)
    (gh,) = torch.autograd.grad(K.box_mean3(one).sum(), one)
    assert gh[0, 0, 0, 0].item() == pytest.approx(1 / 9) and gh[0, 0, 2, 2].item() == pytest.approx(1.0)


def test_box_mean3_gradcheck():
    x = torch.rand(1, 2, 6, 7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(K.box_mean3, (x,))


def test_ssim_with_shared_target_stats_equals_plain_formula():
    """float64: equal to 1e-12 (values and gradients). float32: SSIM's variances (E[x^2] - mu^2) cancel, so any order of
    the window sums moves a pixel by ~1e-6; ours must be no further from the float64 truth than the plain formula in
    float32 (x2), and the mean within 1e-6 relative."""
    g = torch.Generator().manual_seed(2)
    y = torch.rand(2, 3, 24, 40, generator=g, dtype=torch.float64)
    x = (y + 0.1 * torch.randn(y.shape, generator=g, dtype=torch.float64)).clamp(0, 1).requires_grad_()
    ref = L.ssim_reference(x, y)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    stats = K.window_stats(y)
    for ours in (K.ssim_dissimilarity(x, y), K.ssim_dissimilarity(x, stats)):
        assert (ours - ref).abs().max().item() <= 1e-12
        (g_ours,) = torch.autograd.grad(ours.sum(), x)
        assert (g_ours - g_ref).abs().max().item() <= 1e-12 * g_ref.abs().max().item()
    pe_plain = 0.85 * ref.mean(1, keepdim=True) + 0.15 * (x - y).abs().mean(1, keepdim=True)
    assert (L.photometric_error(x, y, target_stats=stats) - pe_plain).abs().max().item() <= 1e-12

    x32, y32 = x.detach().float(), y.float()
    plain_err = (L.ssim_reference(x32, y32).double() - ref).abs().max().item()
    ours32 = K.ssim_dissimilarity(x32, K.window_stats(y32)).double()
    assert 0 < plain_err < 1e-5
    assert (ours32 - ref).abs().max().item() <= 2 * plain_err
    assert abs(ours32.mean().item() - ref.mean().item()) <= 1e-6 * ref.mean().item()


def _pe_cases(dtype):
    g = torch.Generator().manual_seed(3)
    y = torch.rand(2, 3, 21, 34, generator=g, dtype=dtype)
    near = (y + 0.1 * torch.randn(y.shape, generator=g, dtype=dtype)).clamp(0, 1)
    wild = 3 * torch.rand(y.shape, generator=g, dtype=dtype) - 1  # values outside [0, 1]: SSIM < 0 in places
    up = torch.rand(2, 1, 21, 34, generator=g, dtype=dtype)
    return y, (near, wild), up


def test_fused_photometric_error_equals_the_plain_formula_float64():
    """The hand-written backward against autograd through the plain formula: values and gradients to 1e-12."""
    y, xs, up = _pe_cases(torch.float64)
    stats = K.window_stats(y)
    for x in xs:
        x = x.clone().requires_grad_()
        ref = K.photometric_error_plain(x, y)
        (g_ref,) = torch.autograd.grad(ref, x, up)
        for ours in (L.photometric_error(x, y), L.photometric_error(x, y, target_stats=stats)):
            assert (ours - ref).abs().max().item() <= 1e-12
            (g_ours,) = torch.autograd.grad(ours, x, up)
            assert (g_ours - g_ref).abs().max().item() <= 1e-12 * g_ref.abs().max().item()
    small = torch.rand(1, 2, 6, 7, dtype=torch.float64, requires_grad=True)
    target = torch.rand(1, 2, 6, 7, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: L.photometric_error(t, target), (small,))


def test_fused_photometric_error_float32_is_as_close_to_the_truth_as_the_plain_formula():
    """float32 against the float64 truth. SSIM's variances (E[x^2] - mu^2) cancel, so both ways of computing it round
    a pixel's value by up to ~1e-6 and its gradient by up to ~1e-5 of the largest gradient (seeds 0-7: the plain
    formula's worst gradient pixel 1.6e-6 to 6.6e-6, ours 0.86x to 1.95x of it, RMS 0.96x to 1.13x). Ours: values no
    further than 2x the plain formula's worst pixel, gradients as close in RMS (1.25x) and the worst pixel within 3x."""
    y64, xs, up = _pe_cases(torch.float64)
    for x64 in xs:
        x64 = x64.clone().requires_grad_()
        truth = K.photometric_error_plain(x64, y64)
        (g_truth,) = torch.autograd.grad(truth, x64, up)
        x32, y32, up32 = x64.detach().float().requires_grad_(), y64.float(), up.float()
        plain = K.photometric_error_plain(x32, y32)
        (g_plain,) = torch.autograd.grad(plain, x32, up32)
        ours = L.photometric_error(x32, y32)
        (g_ours,) = torch.autograd.grad(ours, x32, up32)
        plain_err = (plain.double() - truth).abs().max().item()
        assert 0 < plain_err < 1e-5
        assert (ours.double() - truth).abs().max().item() <= 2 * plain_err
        e_plain, e_ours = (g_plain.double() - g_truth).abs(), (g_ours.double() - g_truth).abs()
        assert e_ours.pow(2).mean().sqrt().item() <= 1.25 * e_plain.pow(2).mean().sqrt().item()
        assert e_ours.max().item() <= 3 * e_plain.max().item() <= 3e-5 * g_truth.abs().max().item()
        assert abs(ours.double().mean().item() - truth.mean().item()) <= 1e-6 * truth.mean().item()


def test_photometric_error_passes_a_gradient_to_a_target_that_needs_one():
    x, y = torch.rand(1, 3, 6, 8, dtype=torch.float64), torch.rand(1, 3, 6, 8, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(L.photometric_error(x, y).sum(), y)
    (g_ref,) = torch.autograd.grad(K.photometric_error_plain(x, y).sum(), y)
    assert g.abs().sum().item() > 0 and torch.equal(g, g_ref)


def test_photometric_error_outside_the_fast_path_is_the_plain_formula():
    """Stats that require grad, broadcasting and mixed dtypes take the plain formula (gradients included); under
    create_graph the fast path's gradient is the plain formula's, so second derivatives are the plain ones."""
    g = torch.Generator().manual_seed(5)
    y = torch.rand(2, 3, 6, 8, generator=g, dtype=torch.float64, requires_grad=True)
    x = torch.rand(2, 3, 6, 8, generator=g, dtype=torch.float64)
    (g_stats,) = torch.autograd.grad(L.photometric_error(x, y.detach(), target_stats=K.window_stats(y)).sum(), y)
    (g_ref,) = torch.autograd.grad(K.photometric_error_plain(x, y.detach(), target_stats=K.window_stats(y)).sum(), y)
    assert g_stats.abs().sum() > 0 and torch.equal(g_stats, g_ref)
    one = x[:1].clone().requires_grad_()
    assert torch.equal(L.photometric_error(one, y.detach()), K.photometric_error_plain(one, y.detach()))
    x32 = x.float().requires_grad_()
    assert torch.equal(L.photometric_error(x32, y.detach()), K.photometric_error_plain(x32, y.detach()))
    second = []
    for pe in (L.photometric_error, K.photometric_error_plain):
        xg = x.clone().requires_grad_()
        (gx,) = torch.autograd.grad(pe(xg, y.detach()).sum() + (xg**3).sum(), xg, create_graph=True)
        second.append(torch.autograd.grad((gx**2).sum(), xg)[0])
    assert (second[0] - second[1]).abs().max().item() <= 1e-12 * second[1].abs().max().item()


def test_the_reflection_padding_adjoint_is_the_transpose_of_the_padding_both_ways():
    """loss_kernels' adjoint of F.pad(reflect, 1): by torch's internal kernel where it exists, else the plain one; both
    equal autograd's gradient through F.pad exactly (float64), and <x, pad^T g> = <pad x, g>."""
    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 3, 7, 9, generator=g, dtype=torch.float64, requires_grad=True)
    up = torch.rand(2, 3, 9, 11, generator=g, dtype=torch.float64)
    (want,) = torch.autograd.grad(F.pad(x, (1, 1, 1, 1), mode="reflect"), x, up)
    for adjoint in (K.reflection_pad1_adjoint, K.reflection_pad1_adjoint_plain):
        got = adjoint(up)
        assert got.shape == x.shape and torch.allclose(got, want, rtol=0, atol=1e-15)
    assert K._ATEN_REFLECTION_PAD_BACKWARD is not None  # this torch has it: the fast path is the one exercised
    lhs = (x.detach() * K.reflection_pad1_adjoint_plain(up)).sum()
    rhs = (F.pad(x.detach(), (1, 1, 1, 1), mode="reflect") * up).sum()
    assert lhs.item() == pytest.approx(rhs.item(), rel=1e-14)


def test_total_loss_reference_kernels_equal_the_fast_ones():
    g = torch.Generator().manual_seed(6)
    target = torch.rand(2, 3, 16, 24, generator=g, dtype=torch.float64)
    sources = {k: torch.rand(2, 3, 16, 24, generator=g, dtype=torch.float64) for k in (-1, 1)}
    warped = [{k: (target + 0.05 * torch.randn(target.shape, generator=g, dtype=torch.float64)) for k in (-1, 1)}]
    warped = [{k: v.clamp(0, 1).requires_grad_() for k, v in w.items()} for w in warped]
    disps = [torch.rand(2, 1, 16, 24, generator=g, dtype=torch.float64, requires_grad=True)]
    uncs = [torch.rand(2, 1, 16, 24, generator=g, dtype=torch.float64, requires_grad=True)]
    outs = {}
    for kernels in ("fast", "reference"):
        out = L.total_loss(
            target, sources, warped, disps, uncs, L.LossOptions(), torch.Generator().manual_seed(0), kernels
        )
        grads = torch.autograd.grad(out.total, [warped[0][-1], warped[0][1], disps[0], uncs[0]])
        outs[kernels] = (out.total.detach(), grads)
    assert abs(outs["fast"][0].item() - outs["reference"][0].item()) <= 1e-12
    for a, b in zip(outs["fast"][1], outs["reference"][1]):
        assert (a - b).abs().max().item() <= 1e-12 * max(1.0, b.abs().max().item())
    with pytest.raises(ValueError, match="kernels must be one of fast, reference"):
        L.total_loss(target, sources, warped, disps, uncs, kernels="quick")


def test_each_kernels_setting_reaches_its_own_photometric_error_and_ssim(monkeypatch):
    """--kernels reference computes every photometric error with the plain formula and monodepth2's SSIM, and never
    the fast kernel; fast the reverse (counted calls: the agreement test above would pass with either path)."""
    calls = {"plain pe": 0, "plain ssim": 0, "fast pe": 0}

    def counted(name, fn):
        def wrapper(*a, **k):
            calls[name] += 1
            return fn(*a, **k)

        return wrapper

    monkeypatch.setattr(L, "photometric_error_reference", counted("plain pe", L.photometric_error_reference))
    monkeypatch.setattr(L, "ssim_reference", counted("plain ssim", L.ssim_reference))
    monkeypatch.setattr(L.loss_kernels, "photometric_error", counted("fast pe", L.loss_kernels.photometric_error))
    g = torch.Generator().manual_seed(7)
    target = torch.rand(1, 3, 8, 12, generator=g)
    sources = {k: torch.rand(1, 3, 8, 12, generator=g) for k in (-1, 1)}
    warped = [dict(sources)]
    disps = [torch.rand(1, 1, 8, 12, generator=g)]
    # automask on: identity errors of both sources, then the warped ones: 4 photometric errors
    for kernels, want in (("reference", {"plain pe": 4, "plain ssim": 4, "fast pe": 0}),
                          ("fast", {"plain pe": 0, "plain ssim": 0, "fast pe": 4})):  # fmt: skip
        calls.update(dict.fromkeys(calls, 0))
        L.total_loss(target, sources, warped, disps, [None], L.LossOptions(), torch.Generator().manual_seed(0), kernels)
        assert calls == want, (kernels, calls)
