"""Shared test helpers: where the real third-party data lives and how its absence is handled."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CAMLESS_SHARED_DATA", REPO.parent / "shared" / "data"))
REQUIRE_REAL_DATA = os.environ.get("CAMLESS_REQUIRE_REAL_DATA") == "1"

# Under pytest-xdist (the README's `-n 2`) each worker gets its share of the cores, and so do the subprocesses it starts
# (CLI runs, torchrun): OpenMP threads beyond the cores spin against each other and slow every test several times.
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
THREADS = max(1, min(2, os.cpu_count() or 1) // WORKERS)
if WORKERS > 1:
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(THREADS)
torch.set_num_threads(THREADS)


def shared_data(*parts: str) -> Path:
    """Path under ../shared/data; skips the test when absent, fails when CAMLESS_REQUIRE_REAL_DATA=1."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        msg = f"real test data {p} is absent (see ../shared/data/SOURCES.md)"
        if REQUIRE_REAL_DATA:
            pytest.fail(msg + " and CAMLESS_REQUIRE_REAL_DATA=1")
        pytest.skip(msg)
    return p
