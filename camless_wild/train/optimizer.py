"""The training optimizer: torch's Adam, without the fused kernel's copies of channels_last parameters.

The override below reaches into torch's private `Adam._init_group` (written and measured on torch 2.14.1). At import
its signature is checked against that one; on any other, a warning says so and `Adam` is torch's own (the same
numbers, ~15 ms a step slower for the R18 model on the CPU). It can go when torch's fused Adam takes channels_last
tensors without copying them (or flattens a group's memory itself).
"""

from __future__ import annotations

import functools
import inspect
import warnings

import torch

# the parameters of torch.optim.Adam._init_group in torch 2.14.1
INIT_GROUP_PARAMETERS = (
    "self",
    "group",
    "params_with_grad",
    "grads",
    "exp_avgs",
    "exp_avg_sqs",
    "max_exp_avg_sqs",
    "state_steps",
)


def init_group_matches(fn=None) -> bool:
    """Whether torch's Adam._init_group (or fn) has the parameters the override relies on."""
    fn = torch.optim.Adam._init_group if fn is None else fn
    try:
        return tuple(inspect.signature(fn).parameters) == INIT_GROUP_PARAMETERS
    except (TypeError, ValueError):
        return False


@functools.cache
def fused_supported(device_type: str) -> bool:
    """Whether this torch has a fused Adam for the device (the CPU's came in torch 2.4): one step on a scalar."""
    try:
        p = torch.zeros(1, device=device_type, requires_grad=True)
        p.grad = torch.ones(1, device=device_type)
        torch.optim.Adam([p], lr=1e-3, fused=True).step()
        return True
    except (RuntimeError, ValueError, TypeError, NotImplementedError):
        return False


def _dense_view(t: torch.Tensor) -> torch.Tensor:
    """A channels_last 4-D tensor as the dense NHWC view of the same memory; anything else as it is."""
    if t.dim() == 4 and not t.is_contiguous() and t.is_contiguous(memory_format=torch.channels_last):
        return t.permute(0, 2, 3, 1)
    return t


class ViewAdam(torch.optim.Adam):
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


def adam_class(matches: bool) -> type[torch.optim.Adam]:
    """ViewAdam where torch's _init_group is the one it was written for; else torch's Adam, with a warning."""
    if matches:
        return ViewAdam
    warnings.warn(
        f"torch {torch.__version__}: Adam._init_group is not the one camless's optimizer was written for "
        f"(train/optimizer.py); training uses torch's own Adam (the same numbers, a little slower)",
        RuntimeWarning,
        stacklevel=2,
    )
    return torch.optim.Adam


Adam = adam_class(init_group_matches())
