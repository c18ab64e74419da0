"""The CPU speed tricks, in one place: where each lives, what it buys (measured: BENCHMARKS.md, docs/history/), what
behaviour of torch or the C library it relies on, how to turn it off, and a check that it still holds on the torch in
use. When a torch upgrade changes a number or a speed, look here first: `camless info` runs every check.

Every trick is bit-for-bit or float-rounding equal to the plain formula it replaces (each has its test against that
formula); `--kernels reference` turns off those that touch the numbers (the loss kernels, the decoder's dense gradient,
the matrix-product convolutions, the Adam override), so that a run can be compared with the plain path.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Speedup:
    name: str
    where: str  # the module that holds it
    buys: str  # what it was measured to save, and where the measurement is
    relies_on: str  # the behaviour of torch (or glibc) it depends on
    off: str  # how to turn it off
    check: Callable[[], str]  # "" while it holds on the torch in use, else what changed

    def status(self) -> dict:
        try:
            problem = self.check()
        except Exception as e:  # a check that cannot run is a change too
            problem = f"its check failed: {type(e).__name__}: {e}"
        return {"name": self.name, "where": self.where, "buys": self.buys, "off": self.off, "holds": not problem,
                "problem": problem}  # fmt: skip


def _close(a, b, tol: float) -> str:
    err = float((a - b).detach().abs().max())
    return "" if err <= tol else f"it differs from the plain formula by {err:.2e} (tolerance {tol:.0e})"


def _loss_kernels() -> str:
    import torch  # lazy: spares importing torch

    from camless_wild.loss_kernels import photometric_error, photometric_error_plain  # lazy: spares importing torch

    g = torch.Generator().manual_seed(0)
    pred = torch.rand(1, 3, 12, 16, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.rand(1, 3, 12, 16, generator=g, dtype=torch.float64)
    fast, plain = photometric_error(pred, target), photometric_error_plain(pred, target)
    (g_fast,) = torch.autograd.grad(fast.sum(), pred)
    (g_plain,) = torch.autograd.grad(plain.sum(), pred)
    return _close(fast, plain, 1e-12) or _close(g_fast, g_plain, 1e-12)


def _dense_grad() -> str:
    import torch  # lazy: spares importing torch

    from camless_wild.networks.depth_decoder import _dense_grad  # lazy: spares importing torch

    x = torch.rand(2, 6, 4, 5).contiguous(memory_format=torch.channels_last).requires_grad_()
    y = torch.cat([_dense_grad(x), torch.zeros_like(x)], 1)
    (g,) = torch.autograd.grad(y.sum(), x)
    if not g.is_contiguous(memory_format=torch.channels_last):
        return "the gradient is no longer dense in channels_last"
    return _close(g, torch.ones_like(g), 0.0)


def _matmul_conv() -> str:
    import torch  # lazy: spares importing torch

    from camless_wild.networks.matmul_conv import cpu_autocast_enabled  # lazy: spares importing torch

    if cpu_autocast_enabled():
        return "autocast reads as on outside any autocast block"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        if not cpu_autocast_enabled():
            return "autocast on the CPU is not seen (the products would run where oneDNN's bfloat16 should)"
    return ""


def _adam() -> str:
    from camless_wild.train.optimizer import (  # lazy: spares importing torch
        INIT_GROUP_PARAMETERS,
        fused_supported,
        init_group_matches,
    )

    if not fused_supported("cpu"):
        return "this torch has no fused Adam on the CPU (torch's loop runs; the same numbers, slower)"
    if not init_group_matches():
        return f"torch.optim.Adam._init_group no longer takes {INIT_GROUP_PARAMETERS} (torch's own Adam runs)"
    return ""


def _glibc() -> str:

    try:
        libc = ctypes.CDLL(None) if sys.platform.startswith("linux") else None
    except OSError:
        libc = None
    if libc is None or not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return "the C library is not glibc (nothing changes: the memory is handed back as usual)"
    return ""


SPEEDUPS = (
    Speedup(
        "photometric error kernel",
        "loss_kernels.py",
        "SSIM + L1 with the target's window statistics shared and a hand-written backward (docs/history/training-step.md)",
        "autograd.Function; reflection padding's adjoint written by hand",
        "--kernels reference (monodepth2's SSIM through autograd)",
        _loss_kernels,
    ),
    Speedup(
        "decoder's dense gradient",
        "networks/depth_decoder.py",
        "R18 decoder backward 19 -> 7.5 ms a step, bit-identical (the upsampling backward's slow path on a strided slice)",
        "torch.cat passes each input a channel slice of its gradient",
        "--kernels reference",
        _dense_grad,
    ),
    Speedup(
        "small convolutions as matrix products",
        "networks/matmul_conv.py",
        "the low-resolution stride-1 convolutions of R18 (BENCHMARKS.md, benchmarks/matmul_conv.py)",
        "oneDNN's speed on few-row inputs; torch.is_autocast_enabled('cpu') (>= 2.4; older: is_autocast_cpu_enabled)",
        "--kernels reference (oneDNN everywhere); under autocast they step aside",
        _matmul_conv,
    ),
    Speedup(
        "Adam on channels_last parameters",
        "train/optimizer.py",
        "~15 ms a step for R18 on the CPU (the fused kernel's copies of channels_last tensors)",
        "the private torch.optim.Adam._init_group and its signature (torch 2.14.1's)",
        "--kernels reference (torch's Adam loop); another signature: torch's own Adam, with a warning",
        _adam,
    ),
    Speedup(
        "freed memory kept",
        "cpu_memory.py",
        "0.48 -> 0.36 s a step at 96x32, 0.72 -> 0.65 s at 192x64, none at 640x192 (docs/history/training-step.md)",
        "glibc's mallopt (mmap and trim thresholds)",
        "not used outside a CPU training process; numbers unchanged",
        _glibc,
    ),
)


def status() -> list[dict]:
    """Every speed trick with whether it holds on the torch in use ('problem' says what changed)."""
    return [s.status() for s in SPEEDUPS]
