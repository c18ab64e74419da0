"""The CPU speed tricks' one boundary (camless_wild/speedups.py): each check holds on the torch the suite runs on,
names a file that exists, and a check that fails or cannot run reads as a change."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from camless_wild import speedups

PACKAGE = Path(speedups.__file__).parent


def test_every_speed_trick_holds_on_this_torch_and_names_its_module():
    rows = speedups.status()
    assert [r["name"] for r in rows] == [s.name for s in speedups.SPEEDUPS] and len(rows) == 5
    assert all(r["holds"] and r["problem"] == "" for r in rows), [r for r in rows if not r["holds"]]
    for s in speedups.SPEEDUPS:
        assert (PACKAGE / s.where).is_file(), s.where
        assert s.buys and s.relies_on and s.off


def test_a_trick_whose_check_fails_or_cannot_run_reads_as_changed():
    base = speedups.SPEEDUPS[0]
    changed = replace(base, check=lambda: "it differs").status()
    assert not changed["holds"] and changed["problem"] == "it differs"

    def broken() -> str:
        raise AttributeError("module 'torch' has no attribute 'x'")

    gone = replace(base, check=broken).status()
    assert not gone["holds"] and "AttributeError" in gone["problem"]


def test_the_loss_kernel_check_sees_a_kernel_that_differs_from_its_formula(monkeypatch):
    """The check compares the fast kernel with the plain formula: a kernel off by a little fails it."""
    from camless_wild import loss_kernels

    fast = loss_kernels.photometric_error
    monkeypatch.setattr(loss_kernels, "photometric_error", lambda p, t: fast(p, t) * (1 + 1e-9))
    assert "differs from the plain formula" in speedups._loss_kernels()
