"""Benchmark scripts run at a tiny size and print their table, so that they do not break quietly when the library
changes (their real sizes are in BENCHMARKS.md). This caught train_step.py training an uncalibrated clip with the
--camera video default. Every script of benchmarks/ is here but gpu.sh (a device script). monodepth2_step.py needs a
checkout of nianticlabs/monodepth2, which is not shipped (its licence is non-commercial; inference.py's monodepth2 row
likewise): its half that is ours (model_step.py's row) always runs, its monodepth2 half when CAMLESS_MONODEPTH2 names
a checkout. The sizes are the smallest that still go through every stage a script has: a video too short
to calibrate takes the "undetermined" path, a two-step run the training, evaluation and table."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cli_runner
import pytest
from conftest import shared_data
from helpers import encode_mp4, moving_texture

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _video() -> str:
    return str(shared_data("videos", "udacity_lanelines_solidWhiteRight.mp4"))


def _short_clip(tmp: Path) -> str:
    return str(encode_mp4(tmp / "clip.mp4", moving_texture(30, 320, 240), fps=10))


CASES = {
    "inference": lambda tmp: ["--size", "64x32", "--repeats", "1", "--backends", "torch"],
    "ingest": lambda tmp: ["--video", _short_clip(tmp), "--min-frames", "30", "--repeats", "1"],
    "calibrate": lambda tmp: ["--frames", "12", "--only", "straight", "--out", "c"],
    "learning": lambda tmp: [
        *("--steps", "2", "--frames", "6", "--size", "64x32", "--batch", "1", "--val-every", "1"),
        *("--encoder", "resnet18", "--pose-encoder", "resnet18", "--out", "l"),
    ],
    "k_learning": lambda tmp: [
        *("--rungs", "1", "--cameras", "square", "--steps", "2,2,2", "--camera-warmup", "0,0,0"),
        *("--frames", "6", "--size", "64x32", "--batch", "1", "--val-every", "1", "--out", "k"),
    ],
    "camera_modes": lambda tmp: [
        *("--seeds", "0", "--modes", "given,video", "--steps", "2", "--frames", "6", "--val-frames", "3"),
        *("--out", "m"),
    ],
    "cameras_mixed": lambda tmp: [
        *("--modes", "net", "--steps", "2", "--frames", "4", "--val-frames", "3", "--out", "x"),
    ],
    "render": lambda tmp: ["--frames", "2"],
    "k_observability": lambda tmp: ["--pairs", "2", "--fit-steps", "2"],
    "matmul_conv": lambda tmp: ["--size", "64x32", "--batch", "1", "--repeats", "1", "--steps", "1"],
    "model_step": lambda tmp: ["--size", "64x32", "--batch", "1", "--repeats", "1", "--first", "1"],
    "train_step": lambda tmp: [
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
    "loader": lambda tmp: ["--size", "192x64", "--batch", "1", "--workers", "0", "--batches", "2", "--video", _video()],
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_benchmark_script_runs_at_a_tiny_size_and_prints_its_table(name, tmp_path):
    r = cli_runner.run(
        [sys.executable, str(BENCH / f"{name}.py"), *CASES[name](tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "┃" in r.stdout + r.stderr and "Traceback" not in r.stderr, (r.stdout + r.stderr)[-2000:]


def _monodepth2_step():
    sys.path.insert(0, str(BENCH))
    try:
        import monodepth2_step
    finally:
        sys.path.remove(str(BENCH))
    return monodepth2_step


TINY_STEP = ["--size", "64x32", "--batch", "1", "--repeats", "1"]


def test_monodepth2_step_our_row_runs_at_a_tiny_size():
    m = _monodepth2_step()
    row = m.measure_ours(TINY_STEP)  # model_step.py --child OURS in its own process
    assert set(m.ROW_KEYS) <= set(row) and row["median_s"] > 0


def test_monodepth2_step_with_a_checkout_of_monodepth2_prints_its_table(tmp_path):
    checkout = os.environ.get("CAMLESS_MONODEPTH2")
    if not checkout:
        pytest.skip("set CAMLESS_MONODEPTH2 to a checkout of nianticlabs/monodepth2 (not shipped: non-commercial)")
    r = subprocess.run(
        # 128x64: their decoder's reflection padding needs 2 pixels at 1/32 of the size
        [sys.executable, str(BENCH / "monodepth2_step.py"), "--monodepth2", checkout, *TINY_STEP, "--size", "128x64"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "x monodepth2" in r.stdout and "camless " in r.stdout, r.stdout[-2000:]
