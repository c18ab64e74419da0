"""Benchmark scripts run at a tiny size and print their table, so that they do not break quietly when the library
changes (their real sizes are in BENCHMARKS.md). This caught train_step.py training an uncalibrated clip with the
--camera video default. Every script of benchmarks/ is here but gpu.sh (a device script). monodepth2_step.py needs a
checkout of nianticlabs/monodepth2, which is not shipped (its licence is non-commercial; inference.py's monodepth2 row
likewise): its half that is ours (model_step.py's row) always runs, its monodepth2 half when CAMLESS_MONODEPTH2 names
a checkout. The sizes are the smallest that still go through every stage a script has: a video too short
to calibrate takes the "undetermined" path, a two-step run the training, evaluation and table."""

from __future__ import annotations

import math
import os
import re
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
    "torch_versions": lambda tmp: [sys.executable, "--tests", "tests/test_speedups.py"],
}


# per script, the columns of its table that must hold numbers, and their sane range at the tiny sizes above: every
# number-shaped cell of the column finite and within it, and at least one there ("-", "error" and empty cells are not
# numbers; a row name after "@" checks only the rows whose first cell starts with it)
SPEED = {"GF/s": (1, 5000), "ref. s": (0, 3600)}
NUMBERS = {
    "calibrate": {**SPEED, "truth f/W": (0.1, 3), "plain COLMAP": (0.05, 20)},
    "camera_modes": {**SPEED, "abs_rel": (0, 2), "constant": (0.05, 2), "x constant": (0, 20), "train s": (0, 3600)},
    "cameras_mixed": {"truth f/W": (0.1, 3), "held-out abs_rel": (0, 2), "constant": (0.05, 2)},
    "inference": {"ms": (0.01, 60000), "max diff vs eager": (0, 1e-3)},
    "ingest": {"frames decoded": (1, 10**6), "seconds": (0, 600), "source frames/s": (0.1, 10**6)},
    "k_learning": {"fx/W": (0.05, 5), "fy/H": (0.05, 10), "abs_rel": (0, 2)},
    "k_observability": {"fx scaled: pe": (1e-4, 1), "fy scaled: pe": (1e-4, 1)},
    "learning": {"value@held-out abs_rel: best constant": (0.05, 2), "value@held-out abs_rel: final": (0, 2)},
    "loader": {"triplets/s": (0.1, 10**5), "batches/s": (0.01, 10**5)},
    "matmul_conv": {"oneDNN ms": (1e-3, 10**5), "products ms": (1e-3, 10**5), "ratio": (1e-3, 1000)},
    "model_step": {"params (M)": (1, 500), "median s/step": (1e-3, 600), "peak RSS MiB": (10, 10**6)},
    "render": {"plain ms": (0.1, 10**6), "culled ms": (0.1, 10**6)},
    "train_step": {"median s/step": (1e-3, 600), "images/s": (1e-3, 10**5), "peak RSS MiB": (10, 10**6)},
    "torch_versions": {"passed": (1, 10**4), "failed": (0, 0), "s": (0, 600)},
}


def table_cells(text: str) -> list[dict[str, str]]:
    """The rows of every rich table in text, as {header: cell} (a header printed on several lines joined by spaces)."""
    rows, header, pieces = [], None, []
    for line in text.splitlines():
        if line.startswith("┃"):
            pieces.append([c.strip() for c in line.strip().strip("┃").split("┃")])
        elif line.startswith("┡") and pieces:
            header = [" ".join(p[i] for p in pieces if p[i]) for i in range(len(pieces[0]))]
            pieces = []
        elif line.startswith("│") and header:
            cells = [c.strip() for c in line.strip().strip("│").split("│")]
            if len(cells) == len(header) and cells[0]:
                rows.append(dict(zip(header, cells)))
        elif line.startswith("└"):
            header = None
    return rows


def number_problems(text: str, columns: dict[str, tuple[float, float]]) -> list[str]:
    """What is wrong with the numbers of the given columns of text's tables ([] when nothing is)."""
    rows, problems = table_cells(text), []
    for spec, (lo, hi) in columns.items():
        column, _, row_name = spec.partition("@")
        cells = [r[column] for r in rows if column in r and r[next(iter(r))].startswith(row_name)]
        values = []
        for cell in cells:
            m = re.match(r"[+-]?(\d+\.?\d*(e[+-]?\d+)?|nan|inf)", cell.lower())
            if m:
                values.append(float(m.group(0)))
        if not values:
            problems.append(f"{spec}: no number in {cells}")
        problems += [f"{spec}: {v} outside [{lo}, {hi}]" for v in values if not (math.isfinite(v) and lo <= v <= hi)]
    return problems


def test_the_number_check_fails_on_a_missing_an_infinite_or_an_absurd_number():
    table = "┃ a ┃ b ┃\n┃   ┃ ms ┃\n┡━━━╇━━━━┩\n│ x │ 1.5 │\n│ y │ {} │\n└───┴────┘\n"
    assert number_problems(table.format("2"), {"b ms": (0, 10), "b ms@y": (1, 3)}) == []
    assert number_problems(table.format("nan"), {"b ms": (0, 10)}) == ["b ms: nan outside [0, 10]"]
    assert number_problems(table.format("-"), {"b ms@y": (0, 10)}) == ["b ms@y: no number in ['-']"]
    assert number_problems(table.format("+2e5 %"), {"b ms": (0, 10)}) == ["b ms: 200000.0 outside [0, 10]"]
    assert number_problems(table.format("2"), {"c": (0, 10)}) == ["c: no number in []"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_benchmark_script_runs_at_a_tiny_size_and_prints_its_numbers(name, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "250")  # rich's width where it has no terminal: whole headers, no wrapped cells
    r = cli_runner.run(
        [sys.executable, str(BENCH / f"{name}.py"), *CASES[name](tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "┃" in r.stdout + r.stderr and "Traceback" not in r.stderr, (r.stdout + r.stderr)[-2000:]
    problems = number_problems(r.stdout + r.stderr, NUMBERS[name])
    assert not problems, (problems, r.stdout[-3000:])


def test_every_benchmark_script_has_its_numbers_checked():
    # the scripts' helpers: speed.py (the machine's speed), conv_flops.py (a step's convolution work; tested by hand)
    scripts = {p.stem for p in BENCH.glob("*.py")} - {"speed", "conv_flops"}
    assert set(NUMBERS) == set(CASES) == scripts - {"monodepth2_step"}, scripts ^ set(CASES)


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
    assert set(m.ROW_KEYS) <= set(row) and row["median_s"] > 0 and row["conv_gflop"] > 0


def test_conv_flops_by_hand():
    """conv_flops.counting against a hand count: 3 -> 4 channels 3x3 on 5x6 (120 outputs), then 4 -> 4 in 2 groups 1x1
    with stride 2 (4 x 3 x 3 = 36 outputs); the first layer's input needs no gradient, the second's does."""
    import torch

    sys.path.insert(0, str(BENCH))
    try:
        from conv_flops import counting
    finally:
        sys.path.remove(str(BENCH))
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.Conv2d(4, 4, 1, stride=2, groups=2))
    with counting() as c:
        net(torch.rand(1, 3, 5, 6))
    first, second = 2 * 120 * 3 * 9, 2 * 36 * 2 * 1
    assert c == {"forward": first + second, "backward": first + 2 * second}
    with counting() as c, torch.no_grad():
        net(torch.rand(1, 3, 5, 6))
    assert c == {"forward": first + second, "backward": 0}
    net(torch.rand(1, 3, 5, 6))  # outside the block: the hook is gone
    assert c["forward"] == first + second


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
    assert "x monodepth2" in r.stdout and "camless " in r.stdout and "conv floor s" in r.stdout, r.stdout[-2000:]
