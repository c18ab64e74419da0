"""The machine's speed, for reading the benchmarks' times at the reference speed (BENCHMARKS.md, "How the times are
read"): `reference seconds = wall seconds x GF/s / REFERENCE_GFLOPS`."""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REFERENCE_GFLOPS = 300.0


def machine_gflops() -> float:
    """The machine's speed now (../shared/tools/machine_speed.py: a 2048^2 float32 matmul on 2 threads, GF/s)."""
    tool = REPO.parent / "shared" / "tools" / "machine_speed.py"
    spec = importlib.util.spec_from_file_location("machine_speed", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return float(mod.gflops(2))


def reference_seconds(wall: float, gflops: float) -> float:
    """Wall seconds at `gflops` -> seconds at the reference speed."""
    return wall * gflops / REFERENCE_GFLOPS
