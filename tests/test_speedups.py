"""The CPU speed tricks: their one boundary (camless_wild/speedups.py: each check holds on the torch the suite runs on,
names a file that exists, and a check that fails or cannot run reads as a change), and each trick against the plain
path it replaces (channels_last, the decoder's dense gradient, the matrix-product convolutions)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from camless_wild import speedups
from camless_wild.networks import CamLessModel, DepthDecoder, ModelOptions, ResnetEncoder

PACKAGE = Path(speedups.__file__).parent


def test_every_speed_trick_holds_on_this_torch_and_names_its_module():
    rows = speedups.status()
    assert [r["name"] for r in rows] == [s.name for s in speedups.SPEEDUPS] and len(rows) == 5
    assert all(r["holds"] and r["problem"] == "" for r in rows), [r for r in rows if not r["holds"]]
    for s in speedups.SPEEDUPS:
        assert (PACKAGE / s.where).is_file(), s.where
        assert s.buys and s.relies_on and s.off


def test_a_trick_whose_check_fails_or_cannot_run_reads_as_changed():
    base = speedups.SPEEDUPS[0]
    changed = replace(base, check=lambda: "it differs").status()
    assert not changed["holds"] and changed["problem"] == "it differs"

    def broken() -> str:
        raise AttributeError("module 'torch' has no attribute 'x'")

    gone = replace(base, check=broken).status()
    assert not gone["holds"] and "AttributeError" in gone["problem"]


def test_the_loss_kernel_check_sees_a_kernel_that_differs_from_its_formula(monkeypatch):
    """The check compares the fast kernel with the plain formula: a kernel off by a little fails it."""
    from camless_wild import loss_kernels

    fast = loss_kernels.photometric_error
    monkeypatch.setattr(loss_kernels, "photometric_error", lambda p, t: fast(p, t) * (1 + 1e-9))
    assert "differs from the plain formula" in speedups._loss_kernels()


def test_channels_last_model_equals_the_nchw_model():
    """The Trainer runs the model in NHWC (faster oneDNN convolutions). float64: outputs and gradients equal the NCHW
    ones to 1e-10. float32 (the oneDNN kernels): outputs to 1e-5 and the loss to 1e-6; float32 gradients are not
    compared element by element, since a rounding difference can flip a ReLU at zero (one flip moves the gradient
    norm by ~1e-3)."""
    import copy

    from camless_wild.networks.model import DepthNet, PoseCameraNet
    from camless_wild.options import LossOptions

    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        torch.manual_seed(0)
        g = torch.Generator().manual_seed(0)
        for net, x in (
            (DepthNet("resnet18", "none", "espcn", True), torch.rand(2, 3, 64, 128, generator=g, dtype=dtype)),
            (PoseCameraNet("resnet18", "none", "free", "learned"), torch.rand(2, 6, 64, 128, generator=g, dtype=dtype)),
        ):
            net = net.to(dtype)
            nhwc = copy.deepcopy(net).to(memory_format=torch.channels_last)
            assert nhwc.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last)
            runs = []
            for m in (net, nhwc):
                out = m(x)
                flat = out["disp"] + out["uncertainty"] if isinstance(out, dict) else list(out)
                w = [
                    torch.randn(t.shape, generator=torch.Generator().manual_seed(i), dtype=dtype)
                    for i, t in enumerate(flat)
                ]
                sum((t * wi).sum() for t, wi in zip(flat, w)).backward()
                runs.append((torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]), flat))
            (g0, f0), (g1, f1) = runs
            for a, b in zip(f0, f1):
                assert (a - b).abs().max().item() <= tol * a.abs().max().item()
            if dtype == torch.float64:
                assert g0.norm() > 0 and ((g0 - g1).norm() / g0.norm()).item() <= tol

        opts = ModelOptions(encoder="resnet18", pose_encoder="resnet18", pretrained="none", camera="net")
        model = CamLessModel(opts).to(dtype)
        nhwc = copy.deepcopy(model).to(memory_format=torch.channels_last)
        color = {k: torch.rand(2, 3, 64, 128, generator=g, dtype=dtype) for k in (-1, 0, 1)}
        batch = {"color": color, "color_aug": color}
        losses = [m.loss(batch, m(batch), LossOptions(automask=False)).total.item() for m in (model, nhwc)]
        assert abs(losses[0] - losses[1]) <= (1e-12 if dtype == torch.float64 else 1e-6) * abs(losses[0])


def test_dense_grad_keeps_the_decoder_gradients_bit_for_bit(monkeypatch):
    """The decoder makes the gradient of each upsampled map dense before the concatenation's channel slice reaches the
    upsampling backward (a slow path on a strided view). Same bits as without it, for both upsamplings."""
    import copy

    from camless_wild.networks import depth_decoder

    x = torch.rand(2, 4, 6, 8).to(memory_format=torch.channels_last).requires_grad_()
    up = torch.rand(2, 7, 6, 8).to(memory_format=torch.channels_last)[:, 2:6]  # a channel slice, as cat passes back
    (g,) = torch.autograd.grad(depth_decoder._DenseGrad.apply(x), x, up)
    assert torch.equal(g, up) and g.is_contiguous(memory_format=torch.channels_last)

    enc = ResnetEncoder("resnet18", "none").to(memory_format=torch.channels_last)
    image = torch.rand(2, 3, 64, 128).to(memory_format=torch.channels_last)
    feats = [f.detach().requires_grad_() for f in enc(image)]
    for upsample in ("nearest", "espcn"):
        torch.manual_seed(0)
        dec = DepthDecoder(enc.num_ch_enc, upsample=upsample).to(memory_format=torch.channels_last)
        runs = []
        for dense in (True, False):
            if not dense:
                monkeypatch.setattr(depth_decoder, "_dense_grad", lambda t: t)
            m = copy.deepcopy(dec)
            out = m(feats)
            total = sum((t * (i + 1)).sum() for i, t in enumerate(out["disp"] + out["uncertainty"]))
            grads = torch.autograd.grad(total, feats + list(m.parameters()))
            runs.append(grads)
        monkeypatch.undo()
        assert all(torch.equal(a, b) for a, b in zip(*runs))


def _graph_ops(t: torch.Tensor) -> list[str]:
    """The names of the autograd nodes behind t."""
    seen, todo, names = set(), [t.grad_fn], []
    while todo:
        f = todo.pop()
        if f is None or f in seen:
            continue
        seen.add(f)
        names.append(type(f).__name__)
        todo += [n for n, _ in f.next_functions]
    return names


@pytest.mark.parametrize("k,bias,nhwc", [(3, False, True), (3, True, False), (5, True, True), (1, True, True)])
def test_matmul_conv_equals_the_convolution(k, bias, nhwc):
    """networks/matmul_conv.py's two products against F.conv2d (stride 1, padding k//2): outputs and the three gradients
    in float64 to 1e-12, gradcheck, the input's memory format kept for the output and its gradient, the weight's for its
    gradient."""
    from camless_wild.networks.matmul_conv import MatmulConv2dFunction

    g = torch.Generator().manual_seed(k)
    fmt = torch.channels_last if nhwc else torch.contiguous_format
    x = torch.randn(2, 5, 3, 4, generator=g, dtype=torch.float64).to(memory_format=fmt).requires_grad_()
    w = torch.randn(7, 5, k, k, generator=g, dtype=torch.float64).to(memory_format=fmt).requires_grad_()
    b = torch.randn(7, generator=g, dtype=torch.float64).requires_grad_() if bias else None
    up = torch.randn(2, 7, 3, 4, generator=g, dtype=torch.float64)
    ours = MatmulConv2dFunction.apply(x, w, b)
    ref = F.conv2d(x, w, b, padding=k // 2)
    assert (ours - ref).abs().max().item() <= 1e-12 * ref.abs().max().item()
    assert ours.is_contiguous(memory_format=fmt)
    inputs = [x, w] + ([b] if bias else [])
    got = torch.autograd.grad(ours, inputs, up)
    for a, r in zip(got, torch.autograd.grad(ref, inputs, up)):
        assert (a - r).abs().max().item() <= 1e-12 * r.abs().max().item()
    assert got[0].is_contiguous(memory_format=fmt) and got[1].is_contiguous(memory_format=fmt)
    assert torch.autograd.gradcheck(lambda *t: MatmulConv2dFunction.apply(*t, *([] if bias else [None])), inputs)


def test_the_training_step_takes_the_products_where_the_rule_says_and_equals_onednns():
    """A training forward of the model at 96x32 (channels_last, as the Trainer runs it) takes the products for the layers
    the rule picks (out ch >= 2 x rows, rows <= 64, weight >= 2^16: layer4's 512 convolutions, among others) and none else; with
    `kernels = "reference"`, or without autograd, none. The loss and every gradient equal oneDNN's (float64, 1e-10)."""
    import copy

    from camless_wild.networks import matmul_conv
    from camless_wild.options import LossOptions

    torch.manual_seed(0)
    opts = ModelOptions(encoder="resnet18", pose_encoder="resnet18", pretrained="none", camera="given")
    model = CamLessModel(opts).double().to(memory_format=torch.channels_last)
    color = {i: torch.rand(2, 3, 32, 96, dtype=torch.float64) for i in (-1, 0, 1)}
    batch = {
        "color": color,
        "color_aug": color,
        "K_norm": torch.tensor([[0.7, 2.1, 0.5, 0.5]] * 2, dtype=torch.float64),
    }
    picked = []
    hooks = [
        m.register_forward_hook(
            lambda m, i, o: picked.append(
                m.computable()
                and i[0].shape[0] * i[0].shape[2] * i[0].shape[3] * matmul_conv.OUT_PER_ROW <= m.out_channels
                and i[0].shape[0] * i[0].shape[2] * i[0].shape[3] <= matmul_conv.ROWS_MAX
                and m.weight.numel() >= matmul_conv.WEIGHT_MIN
            )
        )
        for m in model.modules()
        if isinstance(m, matmul_conv.Conv2d)
    ]
    runs = []
    for kernels in ("fast", "reference"):
        m = copy.deepcopy(model)
        m.kernels = kernels
        picked.clear()
        loss = m.loss(batch, m(batch), LossOptions(automask=False)).total
        n = _graph_ops(loss).count("MatmulConv2dFunctionBackward")
        assert n == (sum(picked) if kernels == "fast" else 0), (kernels, n, sum(picked))
        runs.append((loss.item(), torch.autograd.grad(loss, list(m.parameters()), allow_unused=True)))
        with torch.no_grad():
            assert "MatmulConv2dFunction" not in str(m(batch)["disp"][0].grad_fn)
    for h in hooks:
        h.remove()
    assert sum(picked) >= 9  # layer4's stride-1 convolutions of both encoders, the pose decoder's 3x3s, ...
    (l0, g0), (l1, g1) = runs
    assert abs(l0 - l1) <= 1e-12 * abs(l1)
    for a, b in zip(g0, g1):
        assert (a is None) == (b is None)
        if a is not None:
            assert (a - b).abs().max().item() <= 1e-10 * max(b.abs().max().item(), 1e-30)


def test_under_cpu_autocast_the_products_step_aside():
    """matmul_conv.cpu_autocast_enabled on this torch (the device argument came in torch 2.4; older ones have
    is_autocast_cpu_enabled): off outside torch.autocast, on inside, and a layer the rule would give the products runs
    oneDNN's convolution under autocast (its bfloat16 output)."""
    from camless_wild.networks import matmul_conv

    conv = matmul_conv.Conv2d(256, 512, 3, padding=1)
    x = torch.rand(1, 256, 2, 2, requires_grad=True)
    assert not matmul_conv.cpu_autocast_enabled() and conv.faster(x.shape)
    assert "MatmulConv2dFunction" in str(conv(x).grad_fn)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert matmul_conv.cpu_autocast_enabled()
        y = conv(x)
    assert "MatmulConv2dFunction" not in str(y.grad_fn) and y.dtype == torch.bfloat16
