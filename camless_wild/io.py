"""Atomic writes: every file camless writes appears whole or not at all (temp file in the same folder + rename).

Output paths: a symlink is written through (the temp file goes beside its target and is renamed over the target, so
the link stays a link); an existing FIFO is written directly (a rename would replace the pipe); a folder, and anything
under /dev, /proc or /sys (but /dev/shm, a plain tmpfs), is refused with a ConfigError: renaming over /dev/stdout would
replace the machine's link with a file. Standard output is written through `sys.stdout`, never through a path.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path

from camless_wild.errors import ConfigError, OutputError

_SYSTEM = (Path("/dev"), Path("/proc"), Path("/sys"))
_ALLOWED = (Path("/dev/shm"),)


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path(path: Path) -> Path:
    """The temp name beside `path`, keeping its extension (cv2, numpy and PyAV choose the format by it)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.tmp{path.suffix}") if path.suffix else path.with_name(path.name + ".tmp")


def atomic_replace(tmp: Path, final: Path) -> None:
    """fsync tmp, rename it over final, fsync the folder."""
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_dir(Path(final).parent)


def _link_chain(path: Path) -> list[Path]:
    """path and every path its symlinks lead through, absolute (the last is the file a write lands in)."""
    chain = [Path(os.path.abspath(path))]
    while chain[-1].is_symlink() and len(chain) < 40:
        link = chain[-1]
        # resolve the folders above the link, never the link itself: /dev/stdout -> /proc/self/fd/1 -> a file
        nxt = Path(os.readlink(link))
        chain.append(Path(os.path.abspath(Path(os.path.realpath(link.parent)) / nxt)))
    return chain


def _refuse_system(path: Path, chain: list[Path], what: str) -> None:
    for p in chain + [Path(os.path.realpath(q.parent)) / q.name for q in chain]:  # folders that are links, too
        if any(p.is_relative_to(s) for s in _SYSTEM) and not any(p.is_relative_to(a) for a in _ALLOWED):
            raise ConfigError(f"will not write {path}: it is a system path ({p}), not {what}")


def _refuse_file_above(path: Path, target: Path) -> None:
    """ConfigError when an existing path above target is not a folder (mkdir would fail there)."""
    for above in target.parents:
        if above.exists():
            if not above.is_dir():
                raise ConfigError(f"will not write {path}: {above} is a file, not a folder; give a path in a folder")
            return


def output_target(path: Path) -> Path:
    """The file a write to `path` replaces: symlinks followed; ConfigError for a folder or a system path on the way, or
    a file where a folder above it must be."""
    chain = _link_chain(Path(path))
    _refuse_system(path, chain, "a file; give a file's path")
    if chain[-1].is_dir():
        raise ConfigError(f"will not write {path}: it is a folder; give a file's path")
    _refuse_file_above(path, chain[-1])
    return chain[-1]


def output_folder(path: Path) -> Path:
    """A folder a command writes into (--out), checked before any work: ConfigError for a system path, an existing
    file, or a file where a folder above it must be (the command makes the folder itself)."""
    path = Path(path)
    chain = _link_chain(path)
    _refuse_system(path, chain, "a folder of yours; give another --out")
    target = chain[-1]
    if target.exists() and not target.is_dir():
        raise ConfigError(f"will not write into {path}: it is a file, not a folder; give a folder's path")
    _refuse_file_above(path, target)
    return path


# the system refused the bytes: a full disk or quota, a file size limit, a read-only file system
_REFUSED = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS}


def refused_write(e: BaseException) -> OSError | None:
    """The OSError behind e when it is a refused write (a writer may wrap it: torch's zip writer raises a RuntimeError,
    "unexpected pos ...", with the OSError as its context; h5py raises OSError with the errno)."""
    for cause in (e, e.__context__):
        if isinstance(cause, OSError) and cause.errno in _REFUSED:
            return cause
    return None


def refused_write_error(path: Path, refused: OSError, then: str) -> OutputError:
    """The one line for a write the system refused: what, why, the free space, and what to do."""
    try:
        free = f"{shutil.disk_usage(Path(path).parent).free / 2**20:.0f} MB free there"
    except OSError:
        free = "free space unknown"
    return OutputError(f"cannot write {path} ({os.strerror(refused.errno)}; {free}): make room for it, then {then}")


@contextlib.contextmanager
def atomic_output(path: Path, then: str = "rerun") -> Iterator[Path]:
    """`with atomic_output(p) as tmp: write(tmp)`: renamed over p (or over a symlink's target) on success, removed on
    any error; a write the system refuses (full disk, size limit) is an OutputError saying to make room, then `then`."""
    path = output_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create the folder {path.parent} for {path.name} ({e.strerror})") from None
    tmp = temp_path(path)
    tmp.unlink(missing_ok=True)
    try:
        yield tmp
        atomic_replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        refused = refused_write(e)
        if refused is None:
            raise
        raise refused_write_error(path, refused, then) from None


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write data to path atomically; an existing FIFO is written directly (see the module's docstring)."""
    path = Path(path)
    target = output_target(path)
    if target.exists() and stat.S_ISFIFO(target.stat().st_mode):
        with open(target, "wb") as f:
            f.write(data)
        return path
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return path


def write_text_atomic(path: Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())
