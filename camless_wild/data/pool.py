"""Worker process body for the local ingest pool (importable under the spawn start method)."""

from __future__ import annotations

import os
import threading
import time


def _die_with_parent() -> None:
    """A worker must not outlive a killed parent (kill -9): it would keep writing into the output folder."""
    parent = os.getppid()
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:  # portable fallback
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:
        os._exit(1)


def worker(wid: int, tasks, results, out: str, options) -> None:
    _die_with_parent()
    from camless_wild.data.ingest import process_source

    while True:
        src = tasks.get()
        if src is None:
            return
        row = process_source(src, out, options, on_frames=lambda n: results.put(("frames", wid, n)))
        results.put(("done", wid, row))
