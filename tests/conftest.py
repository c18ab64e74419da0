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


def built_once(tmp_path_factory, name: str, build) -> Path:
    """A folder `build(folder)` fills, built once per test session and shared by the xdist workers (the first one builds
    it under a file lock, the others wait and reuse it; readers must not write into it). Without xdist: a fresh one."""
    from filelock import FileLock

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        out = tmp_path_factory.mktemp(name) / name
        build(out)
        return out
    root = tmp_path_factory.getbasetemp().parent  # the session's folder, above every worker's own
    out, done = root / name / name, root / name / ".built"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            if out.exists():
                import shutil

                shutil.rmtree(out)  # a build that failed half-way
            out.parent.mkdir(parents=True, exist_ok=True)
            build(out)
            done.touch()
    return out


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    """A 16-frame synthetic street at 192x64, ingested: DATA/synthetic (the training units' and the optimizer's tests)."""
    from camless_wild.data.ingest import ingest
    from camless_wild.data.sources import expand_sources
    from camless_wild.world.synth import SynthConfig, write_synthetic

    root = tmp_path_factory.mktemp("syn")
    write_synthetic(root / "video", SynthConfig(width=192, height=64, frames=16, seed=7))
    ingest(expand_sources([str(root / "video")]), root / "data" / "synthetic")
    return root / "data"
