"""pycolmap, loaded quietly: the import with one clear error when it is missing, COLMAP's native stderr silenced, and
the work folders of its databases (removed with their process, or by the next one when it was killed)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from camless_wild.errors import CamlessError

SEED = 0  # COLMAP's RANSAC and mapper draw random numbers: fixed seeds, the same frames give the same answer


class SfmUnavailable(CamlessError):
    """pycolmap is missing or cannot be loaded."""


def load_pycolmap():
    """The pycolmap module, quiet (only its errors reach its log); SfmUnavailable naming the package otherwise."""
    try:
        import pycolmap  # lazy: spares importing pycolmap
    except Exception as e:  # ImportError, or a broken binary (OSError, undefined symbols)
        raise SfmUnavailable(
            f"pycolmap cannot be imported ({type(e).__name__}: {str(e)[:160]}); self-calibration needs it: "
            "pip install 'pycolmap>=4.2' (or ingest with --calibrate off)"
        ) from None
    pycolmap.logging.minloglevel = 2  # glog: errors only
    return pycolmap


def version() -> str | None:
    try:
        return load_pycolmap().__version__
    except SfmUnavailable:
        return None


_quiet_lock = threading.Lock()
_quiet_depth = 0
_saved_fd: int | None = None


@contextlib.contextmanager
def quiet_native_stderr() -> Iterator[None]:
    """COLMAP and Ceres write progress and warnings to the C-level stderr (glog's level does not reach all of them):
    send fd 2 to /dev/null while any thread is inside this block (re-entrant, thread-safe)."""
    global _quiet_depth, _saved_fd
    with _quiet_lock:
        if _quiet_depth == 0:
            try:
                _saved_fd = os.dup(2)
                null = os.open(os.devnull, os.O_WRONLY)
                os.dup2(null, 2)
                os.close(null)
            except OSError:
                _saved_fd = None
        _quiet_depth += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet_depth -= 1
            if _quiet_depth == 0 and _saved_fd is not None:
                os.dup2(_saved_fd, 2)
                os.close(_saved_fd)
                _saved_fd = None


WORK_PREFIX = "camless-sfm-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except OSError:  # it exists, but is another user's
        pass
    return True


def work_folder(root: Path | None = None) -> Path:
    """A new temp folder for one window's COLMAP files (images, databases, models: ~2 MB), named after this process;
    the folders of processes that are gone (killed during calibration: their `finally` never ran) are removed first."""
    root = Path(root or tempfile.gettempdir())
    for old in root.glob(f"{WORK_PREFIX}*-*"):
        pid = old.name[len(WORK_PREFIX) :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f"{WORK_PREFIX}{os.getpid()}-", dir=root))
