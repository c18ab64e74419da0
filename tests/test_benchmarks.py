"""Benchmark scripts run at a tiny size and print their table, so that they do not break quietly when the library
changes (their real sizes are in BENCHMARKS.md). This caught train_step.py training an uncalibrated clip with the
--camera video default. Not yet here (issue 24): monodepth2_step.py and inference.py's monodepth2 row (they need a
checkout of monodepth2, which is not shipped: its licence is non-commercial); inference.py (36 s at its smallest),
ingest.py (80 s), calibrate.py, learning.py, k_learning.py, camera_modes.py, cameras_mixed.py (they render and train
for minutes): each needs a smaller smoke size first."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import shared_data

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _video() -> str:
    return str(shared_data("videos", "udacity_lanelines_solidWhiteRight.mp4"))


CASES = {
    "render": lambda: ["--frames", "2"],
    "k_observability": lambda: ["--pairs", "2", "--fit-steps", "2"],
    "model_step": lambda: ["--size", "64x32", "--batch", "1", "--repeats", "1", "--first", "1"],
    "train_step": lambda: [
        "--size",
        "192x64",
        "--batch",
        "1",
        "--steps",
        "2",
        "--workers",
        "0",
        "--only",
        "monodepth2",
    ],
    "loader": lambda: ["--size", "192x64", "--batch", "1", "--workers", "0", "--batches", "2", "--video", _video()],
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_benchmark_script_runs_at_a_tiny_size_and_prints_its_table(name, tmp_path):
    r = subprocess.run(
        [sys.executable, str(BENCH / f"{name}.py"), *CASES[name]()],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "┃" in r.stdout + r.stderr and "Traceback" not in r.stderr, (r.stdout + r.stderr)[-2000:]
