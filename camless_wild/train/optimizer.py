"""The training optimizer: torch's Adam, without the fused kernel's copies of channels_last parameters."""

from __future__ import annotations

import torch


def _dense_view(t: torch.Tensor) -> torch.Tensor:
    """A channels_last 4-D tensor as the dense NHWC view of the same memory; anything else as it is."""
    if t.dim() == 4 and not t.is_contiguous() and t.is_contiguous(memory_format=torch.channels_last):
        return t.permute(0, 2, 3, 1)
    return t


class Adam(torch.optim.Adam):
    """torch.optim.Adam. With fused=True, a parameter whose tensors (value, gradient, both moments) are all
    channels_last is handed to the fused kernel as the dense NHWC view of its memory: Adam is elementwise, so the
    update is the same, bit for bit, and the kernel does not copy each such tensor to NCHW and back (15 of the 30 ms
    of the R18 model's step on the build machine)."""

    def _init_group(self, group, params, grads, exp_avgs, exp_avg_sqs, *rest):
        has_complex = super()._init_group(group, params, grads, exp_avgs, exp_avg_sqs, *rest)
        if group.get("fused") and not group.get("amsgrad"):
            for i, ts in enumerate(zip(params, grads, exp_avgs, exp_avg_sqs)):
                views = [_dense_view(t) for t in ts]
                if all(v is not t for v, t in zip(views, ts)):  # all four or none: the views must line up
                    params[i], grads[i], exp_avgs[i], exp_avg_sqs[i] = views
        return has_complex
