"""One training step as the trainer takes it: --amp keeps the geometry and the loss in float32, --kernels reference
and fast train the same 20 steps, and the memory of large freed tensors is kept (cpu_memory.py)."""

import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from camless_wild.config import resolve
from camless_wild.data.datasets import TripletDataset, open_dataset
from camless_wild.train.trainer import Trainer

CAMLESS = str(Path(sys.executable).with_name("camless"))


def test_amp_keeps_the_geometry_and_the_loss_in_float32(synthetic, tmp_path):
    """--amp autocasts the networks only: with depth, pose and K given, the warp under bfloat16 autocast is the float32
    warp exactly (a bfloat16 bmm would move a pixel coordinate of 192 by up to 0.5 px), and training steps stay finite."""
    from camless_wild.networks import CamLessModel, ModelOptions

    data = TripletDataset([open_dataset("synthetic", synthetic / "synthetic")], 192, 64, augment_on=False)
    items = [data[(0, i, 0)] for i in range(2)]
    batch = torch.utils.data.default_collate(items)
    model = CamLessModel(
        ModelOptions(encoder="resnet18", pose_encoder="resnet18", pretrained="none", depth="given", pose="given")
    )
    model.options.camera = "given"
    with torch.no_grad():
        plain = model(batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            amp = model(batch)
            loss = model.loss(batch, amp).total
    assert (
        amp["disp"][0].dtype == torch.float32 and amp["K_norm"].dtype == torch.float32 and loss.dtype == torch.float32
    )
    for s in range(4):
        for k in (-1, 1):
            assert torch.equal(amp["warped"][s][k], plain["warped"][s][k])
    flags = dict(data=[str(synthetic)], mix="synthetic", size="192x64", batch_size=2, encoder="resnet18")
    flags.update(pose_encoder="resnet18", pretrained="none", steps=3, workers=0, amp=True, log_every=1, camera="net")
    t = Trainer(resolve(None, None, flags), tmp_path / "run")
    assert t.amp_dtype == torch.bfloat16 and not t.scaler.is_enabled()
    result = t.fit()
    assert result["step"] == 3 and result["nonfinite_skipped"] == 0 and np.isfinite(result["last"]["loss"])


def test_kernels_reference_and_fast_train_the_same_20_steps(synthetic, tmp_path):
    """--kernels reference (monodepth2's SSIM with avg_pool2d, autograd's decoder gradient, torch's Adam loop) against
    fast: 20 training steps (the Trainer's model, optimizer, data and step) from the same start, every loss within 1e-5
    relative. In float64: in float32 the two SSIMs differ by ~1e-6 a pixel, enough to flip auto-mask pixels whose warp
    and identity errors tie, and one flipped pixel moves the loss by ~1e-5 already at step 1. (NCHW here: the NHWC views
    of the fused Adam have their own test above.) Even in float64 the agreement holds only where no pixel ties: the
    minimum over sources and the auto-mask's comparison have gradients that jump, so a rounding difference at a tie
    becomes a weight difference of order lr; measured: with batch 1 the losses parted from step 3 (8e-6 at step 4), with
    batch 2 (here) they stay within 1e-13 for 20 steps."""
    losses = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the measurement below was made on one thread (xdist's workers run on one each)
    try:
        _twenty_steps(synthetic, tmp_path, losses)
    finally:
        torch.set_num_threads(threads)
    assert losses["fast"][-1] < 0.95 * losses["fast"][0]  # it trained
    rel = np.abs(losses["fast"] - losses["reference"]) / np.abs(losses["reference"])
    assert rel.max() <= 1e-5, rel


def _twenty_steps(synthetic, tmp_path, losses: dict) -> None:
    from camless_wild.train import optimizer
    from camless_wild.train.data_feed import to_device, train_loader

    def double(b):
        if isinstance(b, dict):
            return {k: double(v) for k, v in b.items()}
        return b.double() if isinstance(b, torch.Tensor) and b.is_floating_point() else b

    for kernels in ("fast", "reference"):
        flags = dict(data=[str(synthetic)], mix="synthetic", size="64x32", batch_size=2, encoder="resnet18")
        flags.update(pose_encoder="resnet18", pretrained="none", steps=20, workers=0, seed=3)
        flags.update(kernels=kernels, camera="given")
        t = Trainer(resolve(None, None, flags), tmp_path / kernels)
        assert t.model.depth.decoder.dense_grad == (kernels == "fast")
        assert isinstance(t.optimizer, optimizer.ViewAdam) == (kernels == "fast")
        t.model.double().to(memory_format=torch.contiguous_format)  # float64 convolutions are slow in NHWC
        got = []
        t.sampler.set_epoch(0, 0)
        while len(got) < 20:
            for batch in train_loader(t.dataset, t.sampler, t.cfg, t.info.device):
                got.append(t.train_step(double(to_device(batch, t.info.device))).loss)
                t.step += 1
                if len(got) == 20:
                    break
        losses[kernels] = np.array(got)


_FAULTS = """
import resource, torch
from camless_wild.cpu_memory import keep_freed_memory

torch.set_num_threads(2)
torch.manual_seed(0)
# ResNet's last stage at a small training size, NHWC as the Trainer's model: its 9.4 MB weight gradients, made and freed
# every step, are what page-faulted (the profile of R18/R18 at 96x32 and 192x64)
net = torch.nn.Sequential(torch.nn.Conv2d(512, 512, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(512, 512, 3, padding=1))
net = net.to(memory_format=torch.channels_last)
x = torch.rand(4, 512, 2, 6).contiguous(memory_format=torch.channels_last)

def faults(steps):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        net.zero_grad(set_to_none=True)
        net(x).square().mean().backward()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults(2)
plain = faults(4)
first = keep_freed_memory()
faults(2)
kept = faults(4)
print(plain, first, keep_freed_memory(), kept)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")
def test_backward_steps_stop_page_faulting_freed_gradients_in_again_once_memory_is_kept(tmp_path):
    # measured: 4 steps page-faulted 83,800 pages in plain glibc, 0 kept (1 or 2 threads); with the whole R18/R18 model
    # at 96x32 on 2 threads, 136,000-142,000 against 20-3,500 (0.48 -> 0.36 s a step)
    script = tmp_path / "faults.py"
    script.write_text(_FAULTS)
    # a fresh interpreter: a forked copy of the fork server starts from the server's heap
    out = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    plain, first, again, kept = out.stdout.split()
    assert (first, again) == ("True", "True")
    assert int(kept) * 10 < int(plain), (plain, kept)
