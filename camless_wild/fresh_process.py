"""A function called in a fresh Python process, and a process that dies with its parent.

Why a fresh process: COLMAP's mapper keeps state between calls in one process (docs/method.md 2d): the long
reconstruction of one street gave f/W 0.9031244 in every fresh process and 0.9031124 in a process that had calibrated
nine other videos first (and 0.9029623 in a fresh process after the video's windows), and its two starts mapped at
once in two threads moved in the third digit. Each mapping of the self-calibration (sfm.map_frames) therefore runs in
a new process of its own: the same answer whatever ran before (0.9031244 every time), and mappings on two cores at
once.

subprocess, not multiprocessing: the ingest pool's workers are daemonic processes, which multiprocessing forbids to
have children. The call's arguments and result travel as pickles in files of a given folder.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from camless_wild.errors import CamlessError

# the child: the parent's import path first, then the call
_BOOT = (
    "import pickle, sys; job = pickle.load(open(sys.argv[1], 'rb')); sys.path[:] = job['path']; "
    "from camless_wild.fresh_process import _child; _child(sys.argv[1], sys.argv[2], int(sys.argv[3]))"
)


def die_with_parent(parent: int | None = None) -> None:
    """Make this process end when its parent does (kill -9 included): a worker left behind would keep the CPU and
    write into folders of a run that is gone. parent: the pid expected (a parent that died before this call -> exit)."""
    parent = os.getppid() if parent is None else parent
    try:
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


class Cancelled(Exception):
    """A call whose `cancel` event was set before it ended: its process was killed."""


def call(function: str, *args: Any, folder: Path, cancel: threading.Event | None = None) -> Any:
    """function ("package.module:name") called with args in a new Python process -> its result; its exception raised
    here again. folder: where the call's two files go (the caller's work folder). One thread of the caller waits.
    cancel: once set, the process is killed and Cancelled raised (a speculative call no longer needed)."""
    folder = Path(folder)
    job = folder / f"call-{os.getpid()}-{threading.get_ident()}-{time.monotonic_ns()}.pkl"
    out = job.with_suffix(".out")
    with open(job, "wb") as f:
        pickle.dump({"path": list(sys.path), "function": function, "args": args}, f)
    child = subprocess.Popen([sys.executable, "-c", _BOOT, str(job), str(out), str(os.getpid())])
    try:
        while True:
            try:
                code = child.wait(None if cancel is None else 0.1)
                break
            except subprocess.TimeoutExpired:
                if cancel.is_set():
                    raise Cancelled(function) from None
    finally:
        if child.poll() is None:  # the caller was interrupted: the child goes too
            child.kill()
            child.wait()
        job.unlink(missing_ok=True)
    if not out.exists():
        why = f"signal {-code}" if code < 0 else f"exit status {code}"
        raise CamlessError(
            f"the process that ran {function} ended with {why} and no result (out of memory?); run the command again"
        )
    with open(out, "rb") as f:
        ok, value = pickle.load(f)
    out.unlink()
    if not ok:
        raise value
    return value


def _child(job: str, out: str, parent: int) -> None:
    die_with_parent(parent)
    with open(job, "rb") as f:
        spec = pickle.load(f)
    module, name = spec["function"].split(":")
    try:
        result = (True, getattr(importlib.import_module(module), name)(*spec["args"]))
    except Exception as e:  # travels to the parent, raised there
        result = (False, e)
    try:
        data = pickle.dumps(result)
    except Exception as e:  # an exception or result that does not pickle: its words travel
        data = pickle.dumps((False, CamlessError(f"{spec['function']}: {type(e).__name__}: {e}")))
    tmp = out + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, out)
