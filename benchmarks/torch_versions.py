"""The suite's training-step, loss, optimizer and speed-trick tests on other torches: is pyproject's torch floor one
they pass on, and does the newest torch on the registry break a trick?

Each PYTHON is an interpreter of a virtual environment with another torch and this project installed in it, e.g.

    python3 -m venv /tmp/t216 && PIP_CONSTRAINT=/dev/null /tmp/t216/bin/pip install torch==2.16.0 -e '.[dev]'

(PIP_CONSTRAINT=/dev/null: this workplace's pip is capped at torch 2.14.1). For each, the script runs the tests of
CHECKS with that interpreter (one process, -n 0) and prints one table: torch's version, passed / failed / skipped,
which failed, the seconds, and whether every CPU speed trick holds there (camless_wild/speedups.py).

    python benchmarks/torch_versions.py /tmp/t213/bin/python /tmp/t216/bin/python
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
CHECKS = [  # the loss, the networks and their training step, the optimizer, the speed tricks
    "tests/test_losses.py",
    "tests/test_networks.py",
    "tests/test_speedups.py",
    "tests/test_optimizer.py",
    "tests/test_train_step.py",
]
INFO = (
    "import json, torch; from camless_wild.speedups import status; "
    "print(json.dumps({'torch': torch.__version__, 'speedups': status()}))"
)


def check(python: str, deselect: list[str], tests: list[str]) -> dict:
    info = subprocess.run([python, "-c", INFO], capture_output=True, text=True, cwd=ROOT)
    if info.returncode:
        return {"python": python, "torch": "cannot import", "error": info.stderr.strip().splitlines()[-1:]}
    facts = json.loads(info.stdout.strip().splitlines()[-1])
    t0 = time.time()
    args = [python, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", *tests]
    args += [a for d in deselect for a in ("--deselect", d)]
    r = subprocess.run(args, capture_output=True, text=True, cwd=ROOT)
    tail = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|error)", tail)}
    failed = re.findall(r"^FAILED (\S+)", r.stdout, re.M) + re.findall(r"^ERROR (\S+)", r.stdout, re.M)
    return {
        "python": python,
        "torch": facts["torch"],
        "passed": counts.get("passed", 0),
        "failed": counts.get("failed", 0) + counts.get("error", 0),
        "skipped": counts.get("skipped", 0),
        "failures": failed,
        "seconds": time.time() - t0,
        "tricks": [s["name"] for s in facts["speedups"] if not s["holds"]],
        "summary": tail,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("python", nargs="+", help="interpreters of venvs with another torch and this project")
    ap.add_argument("--deselect", action="append", default=[], help="a test id not to run (say why in BENCHMARKS.md)")
    ap.add_argument("--tests", nargs="+", default=CHECKS, help="test files or ids to run instead of CHECKS")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    a = ap.parse_args()
    rows = [check(p, a.deselect, a.tests) for p in a.python]
    t = Table(title="the training step, loss, optimizer and speed-trick tests on other torches (CPU)")
    for col in ("python", "torch", "passed", "failed", "skipped", "failed tests", "s", "tricks that do not hold"):
        t.add_column(col)
    for r in rows:
        if "error" in r:
            t.add_row(r["python"], r["torch"], "-", "-", "-", " ".join(r["error"]), "-", "-")
            continue
        fails = ", ".join(f.split("::")[-1] for f in r["failures"]) or "-"
        t.add_row(r["python"], r["torch"], str(r["passed"]), str(r["failed"]), str(r["skipped"]), fails,
                  f"{r['seconds']:.0f}", ", ".join(r["tricks"]) or "none")  # fmt: skip
    Console(width=200).print(t)
    if a.deselect:
        print("not run: " + ", ".join(a.deselect))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    sys.exit(1 if any(r.get("failed") or "error" in r for r in rows) else 0)


if __name__ == "__main__":
    main()
