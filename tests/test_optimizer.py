"""The training optimizer (train/optimizer.py): torch's Adam with channels_last parameters handed to the fused kernel as
views of their memory, bit for bit, and torch's own Adam wherever its private hook or fused kernel is not there."""

import pytest
import torch

from camless_wild.config import TrainConfig, resolve
from camless_wild.train.trainer import Trainer


def test_the_trainers_channels_last_weights_reach_the_fused_kernel_as_views_of_their_memory(
    synthetic, tmp_path, monkeypatch
):
    """The guard of train/optimizer.py: in a real training step, every channels_last weight reaches torch's fused Adam
    kernel as a dense view of its own memory (the same data pointer, contiguous); if torch's Adam stops calling
    _init_group the way ViewAdam relies on, the kernel gets the channels_last tensors and this fails. On a torch whose
    _init_group is another (optimizer.init_group_matches), the trainer steps with torch's own Adam instead."""
    from camless_wild.train import optimizer

    flags = dict(data=[str(synthetic)], mix="synthetic", size="192x64", batch_size=2, encoder="resnet18")
    flags.update(pose_encoder="resnet18", pretrained="none", steps=1, workers=0, camera="net")
    t = Trainer(resolve(None, None, flags), tmp_path / "run")
    assert t.model.depth.encoder.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    if not optimizer.init_group_matches():  # the fallback: torch's Adam, and the step still trains
        assert type(t.optimizer) is torch.optim.Adam
        before = [p.detach().clone() for p in t.model.parameters()]
        t.fit()
        assert any(not torch.equal(a, p) for a, p in zip(before, t.model.parameters()))
        return
    assert all(g["fused"] for g in t.optimizer.param_groups)
    seen = []
    kernel = torch._fused_adam_

    def spy(params, grads, exp_avgs, exp_avg_sqs, *args, **kwargs):
        seen.extend((p.data_ptr(), p.is_contiguous()) for p in params)
        return kernel(params, grads, exp_avgs, exp_avg_sqs, *args, **kwargs)

    monkeypatch.setattr(torch, "_fused_adam_", spy)
    t.fit()
    cl = [
        p
        for p in t.model.parameters()
        if p.grad is not None  # a head without a gradient this step (the principal point's) is not stepped
        and p.dim() == 4
        and not p.is_contiguous()
        and p.is_contiguous(memory_format=torch.channels_last)
    ]
    assert len(cl) > 20 and seen
    reached = dict(seen)
    copied = [tuple(p.shape) for p in cl if reached.get(p.data_ptr()) is not True]
    assert not copied, f"channels_last weights reached the kernel as copies: {copied[:5]}"


def test_the_optimizer_falls_back_to_torchs_adam_when_its_private_hook_changes():
    """Whatever the torch: ViewAdam exactly where its _init_group has the parameters ViewAdam was written for, torch's
    Adam with a warning otherwise; a hook of another shape is refused."""
    from camless_wild.train import optimizer

    assert (optimizer.Adam is optimizer.ViewAdam) == optimizer.init_group_matches()
    assert not optimizer.init_group_matches(lambda self, group, params, grads, state: None)
    with pytest.warns(RuntimeWarning, match="training uses torch's own Adam"):
        assert optimizer.adam_class(False) is torch.optim.Adam
    assert optimizer.adam_class(True) is optimizer.ViewAdam
    assert not optimizer.fused_supported("meta")


def test_our_adam_hands_channels_last_parameters_to_the_fused_kernel_as_views_bit_for_bit():
    """train.optimizer.Adam (the Trainer's) against torch's fused Adam: the same values and moments bit for bit, for
    channels_last weights, a flat bias and a channels_last weight whose gradient once comes in NCHW (that parameter
    takes torch's own copy path that step)."""
    from camless_wild.train.optimizer import Adam

    cl = torch.channels_last
    g = torch.Generator().manual_seed(0)
    start = [torch.randn(4, 3, 3, 3, generator=g).to(memory_format=cl), torch.randn(5, generator=g)]
    start.append(torch.randn(6, 2, 3, 3, generator=g).to(memory_format=cl))
    grads = [
        [
            torch.randn(p.shape, generator=g).to(memory_format=cl if p.dim() == 4 else torch.contiguous_format)
            for p in start
        ]
        for _ in range(3)
    ]
    grads[1][2] = grads[1][2].contiguous()
    finals = []
    for cls in (torch.optim.Adam, Adam):
        ps = [p.clone().requires_grad_() for p in start]
        opt = cls([{"params": ps[:2]}, {"params": ps[2:], "lr": 1e-2}], lr=1e-3, fused=True)
        for gs in grads:
            for p, gr in zip(ps, gs):
                p.grad = gr.clone()
            opt.step()
        finals.append(
            [p.detach().clone() for p in ps] + [opt.state[p][k] for p in ps for k in ("exp_avg", "exp_avg_sq")]
        )
    assert (finals[1][0] - start[0]).abs().min().item() > 0  # every element moved
    assert all(torch.equal(a, b) for a, b in zip(*finals))
    assert finals[1][0].is_contiguous(memory_format=cl)


def test_without_a_fused_kernel_the_optimizer_is_torchs_adam_bit_for_bit():
    """The fallback for a torch without a fused Adam on the device (pyproject allows torch >= 2.3; the CPU's came in
    2.4): build_optimizer then asks for fused=False, and train.optimizer.Adam steps exactly as torch's Adam does."""
    from camless_wild.networks import CamLessModel, ModelOptions
    from camless_wild.train.builders import build_optimizer
    from camless_wild.train.optimizer import Adam

    model = CamLessModel(ModelOptions(encoder="resnet18", pose_encoder="resnet18"))
    opt = build_optimizer(model, TrainConfig(), torch.device("meta"))  # a device without a fused Adam
    assert isinstance(opt, Adam) and not opt.defaults["fused"]
    cl = torch.channels_last
    g = torch.Generator().manual_seed(1)
    start = [torch.randn(4, 3, 3, 3, generator=g).to(memory_format=cl), torch.randn(5, generator=g)]
    grads = [[torch.randn(p.shape, generator=g).to(memory_format=cl if p.dim() == 4 else torch.contiguous_format)
              for p in start] for _ in range(3)]  # fmt: skip
    finals = []
    for cls in (torch.optim.Adam, Adam):
        ps = [p.clone().requires_grad_() for p in start]
        opt = cls(ps, lr=1e-3, fused=False)
        for gs in grads:
            for p, gr in zip(ps, gs):
                p.grad = gr.clone()
            opt.step()
        finals.append([p.detach().clone() for p in ps] + [opt.state[p]["exp_avg_sq"] for p in ps])
    assert (finals[1][0] - start[0]).abs().min().item() > 0 and all(torch.equal(a, b) for a, b in zip(*finals))
