"""Shared test helpers: where the real third-party data lives and how its absence is handled."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CAMLESS_SHARED_DATA", REPO.parent / "shared" / "data"))
REQUIRE_REAL_DATA = os.environ.get("CAMLESS_REQUIRE_REAL_DATA") == "1"

torch.set_num_threads(min(2, os.cpu_count() or 1))


def shared_data(*parts: str) -> Path:
    """Path under ../shared/data; skips the test when absent, fails when CAMLESS_REQUIRE_REAL_DATA=1."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        msg = f"real test data {p} is absent (see ../shared/data/SOURCES.md)"
        if REQUIRE_REAL_DATA:
            pytest.fail(msg + " and CAMLESS_REQUIRE_REAL_DATA=1")
        pytest.skip(msg)
    return p
