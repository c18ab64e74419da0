"""glibc's malloc in a training process on the CPU: the memory of large freed tensors is kept for the next step
instead of being handed back to the operating system.

glibc serves an allocation above its mmap threshold (128 KB at first, raised on the fly up to 32 MB) with a fresh
mmap and unmaps it on free, and trims the top of its heap beyond 128 KB: a tensor of a few MB made every step is then
page-faulted in again every step, 4 KB at a time. At small training sizes that is a large share of a step: the weight
gradients of ResNet's last stage (512x512x3x3, 9.4 MB each) cost the same whatever the image size. Measured (2 cores,
R18/R18, batch 4, one model step; docs/history/training-step.md "Large freed tensors kept"): 0.48 -> 0.36 s at 96x32, 0.72 -> 0.65 s
at 192x64 (the demo's size; medians of four interleaved pairs), no change at 640x192 (batch 2). The numbers are
untouched (only where the memory comes from changes); the cost is that the process keeps its peak heap.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
# allocations up to this come from the heap; a glibc that refuses the larger value gets 32 MB (its documented maximum)
MMAP_THRESHOLDS = (256 << 20, 32 << 20)
TRIM_THRESHOLD = 1 << 30  # freed memory at the top of the heap kept up to this

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once; later calls return the first answer). False where
    the C library is not glibc (macOS, musl, Windows): nothing changes there."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if not sys.platform.startswith("linux"):
        return _done
    try:
        libc = ctypes.CDLL(None)  # the C library this process already runs on
        mallopt = libc.mallopt
        if not hasattr(libc, "gnu_get_libc_version"):  # only glibc has it (musl's mallopt does nothing)
            return _done
    except (OSError, AttributeError):
        return _done
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if any(mallopt(M_MMAP_THRESHOLD, v) == 1 for v in MMAP_THRESHOLDS):
        _done = mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return _done
