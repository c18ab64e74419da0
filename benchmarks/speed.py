"""The machine's speed, for reading the benchmarks' times at the reference speed (BENCHMARKS.md, "How the times are
read"): `reference seconds = wall seconds x GF/s / REFERENCE_GFLOPS`, the GF/s of a float32 2048x2048 matmul on 2
threads (the measure of this workplace's ../shared/tools/machine_speed.py, computed here so that the scripts need
nothing outside the repository)."""

from __future__ import annotations

import statistics
import time

REFERENCE_GFLOPS = 300.0


def machine_gflops(threads: int = 2, n: int = 2048, repeats: int = 9) -> float:
    """The machine's speed now: the median GF/s of `repeats` n x n float32 matmuls on `threads` threads (the caller's
    thread count is restored)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        for _ in range(2):
            a @ b
        rates = []
        for _ in range(repeats):
            t = time.perf_counter()
            a @ b
            rates.append(2 * n**3 / (time.perf_counter() - t) / 1e9)
    finally:
        torch.set_num_threads(before)
    return statistics.median(rates)


def reference_seconds(wall: float, gflops: float) -> float:
    """Wall seconds at `gflops` -> seconds at the reference speed."""
    return wall * gflops / REFERENCE_GFLOPS


class Reading:
    """The machine's speed read when a benchmark starts (here) and when it ends (`done`): the mean of both converts its
    times (`ref`), and `title` says both for its table."""

    def __init__(self) -> None:
        self.before = machine_gflops()
        self.after: float | None = None

    def done(self) -> Reading:
        if self.after is None:
            self.after = machine_gflops()
        return self

    @property
    def gflops(self) -> float:
        return (self.before + self.done().after) / 2

    def ref(self, wall: float) -> float:
        return reference_seconds(wall, self.gflops)

    def title(self) -> str:
        self.done()
        return f"machine {self.before:.0f} GF/s before, {self.after:.0f} after (reference {REFERENCE_GFLOPS:.0f})"
