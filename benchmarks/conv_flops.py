"""The floating-point work of a training step's convolutions, counted as the step runs: what no implementation of the
same network avoids, so that a step's time can be set against it (monodepth2_step.py, model_step.py).

Every call of an nn.Conv2d (and its subclasses: ours, torchvision's, monodepth2's) counts 2 x (output elements) x
(input channels per group) x (kernel taps) for its forward; its backward the same again for the weight gradient (when the
weight is trained) and again for the input gradient (when the input needs one: not the network's first layer).
Bias, normalisation and activations are not counted (a few percent of a ResNet's work).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def counting() -> Iterator[dict]:
    """Within the block, the FLOPs of every convolution's forward and (to come) backward, in the dict yielded:
    {"forward": n, "backward": n}."""
    import torch
    from torch import nn

    total = {"forward": 0, "backward": 0}

    def hook(module, args, out) -> None:
        if not isinstance(module, nn.Conv2d) or not isinstance(out, torch.Tensor):
            return
        kh, kw = module.kernel_size
        flops = 2 * out.numel() * int(module.in_channels // module.groups) * int(kh) * int(kw)
        total["forward"] += flops
        if torch.is_grad_enabled():
            total["backward"] += flops * (int(module.weight.requires_grad) + int(args[0].requires_grad))

    handle = nn.modules.module.register_module_forward_hook(hook)
    try:
        yield total
    finally:
        handle.remove()
