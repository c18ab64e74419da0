"""fresh_process: a function run in a new Python process, its result or exception back, and a call cancelled (the
speculative second start of a lone mapping, sfm.map_frames) kills its process."""

import threading
import time
from pathlib import Path

import pytest

from camless_wild import fresh_process


def children_in(folder: Path) -> list[str]:
    """The pids of live processes whose command line names a file in folder."""
    out = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and str(folder) in (p / "cmdline").read_bytes().decode(errors="replace"):
                out.append(p.name)
        except OSError:
            pass
    return out


def test_a_call_returns_its_result_or_raises_its_exception(tmp_path):
    import os

    assert fresh_process.call("os:getppid", folder=tmp_path) == os.getpid()  # it ran in a child of this process
    assert fresh_process.call("math:hypot", 3.0, 4.0, folder=tmp_path) == 5.0  # the arguments went, the result came
    with pytest.raises(ValueError):
        fresh_process.call("math:sqrt", -1.0, folder=tmp_path)
    assert list(tmp_path.iterdir()) == []  # the call's files are gone


def test_a_cancelled_call_kills_its_process_and_raises_cancelled(tmp_path):
    stop = threading.Event()
    result = {}

    def waiting():
        t = time.time()
        try:
            fresh_process.call("time:sleep", 60.0, folder=tmp_path, cancel=stop)
        except fresh_process.Cancelled:
            result["cancelled_after"] = time.time() - t

    th = threading.Thread(target=waiting)
    th.start()
    for _ in range(100):  # the child is up
        if children_in(tmp_path):
            break
        time.sleep(0.05)
    assert children_in(tmp_path), "the call's process did not start"
    stop.set()
    th.join(10)
    assert not th.is_alive() and result["cancelled_after"] < 10
    assert children_in(tmp_path) == [] and list(tmp_path.iterdir()) == []
    assert fresh_process.call("math:sqrt", 4.0, folder=tmp_path, cancel=threading.Event()) == 2.0  # not set: runs
