"""`camless` commands for the tests, each in a real process of its own, forked from a server that has imported the
libraries once. Importing torch, cv2, h5py, av and pycolmap costs a fresh interpreter 2.5-5 s of CPU on the build
machine, and the suite runs about a hundred commands.

`run(cmd, ...)` takes what `subprocess.run` takes, for a `cmd` that starts with the installed `camless` (or is
`[sys.executable, SCRIPT.py, ...]`, a benchmark script, run as `python SCRIPT.py` runs it). It returns a
`subprocess.CompletedProcess`. The command runs as the installed entry point runs it: `camless_cli.app.main` with the
test's argv, environment and working folder, and its own stdin (/dev/null), stdout and stderr (pipes, the file given,
or /dev/null). It exits as the interpreter would (threads joined, atexit, streams flushed; only the modules' teardown is left
out) and with its own status; a signal gives a negative returncode, as with subprocess. Spawned children (pools, Dask) start from the entry script, as
they would under the real command.

A fresh interpreter runs the command instead when `env` is given (what it changes, e.g. PYTHONPATH, acts at import
time), when CAMLESS_TEST_FRESH=1, or when the server cannot start. Tests that check what a fresh process imports, or
that kill a command, start it with subprocess themselves.

Run as a script, this file is the server: `python cli_runner.py SOCKET`, one per test process, ending when its stdin
closes.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

CAMLESS = str(Path(sys.executable).with_name("camless"))
# what the commands import; camless_cli itself is left to each command (its consoles read the terminal when made)
PRELOAD = (
    "numpy", "pandas", "cv2", "av", "h5py", "PIL.Image", "rich.console", "typer", "pycolmap", "torch", "torchvision",
    "camless_wild.train.trainer", "camless_wild.inference", "camless_wild.data.ingest", "camless_wild.selfcalib",
    "camless_wild.calibrate", "camless_wild.eval.protocols", "camless_wild.demo", "camless_wild.export",
    "camless_wild.predict", "camless_wild.data.kitti.prepare",
)  # fmt: skip

_server: tuple[subprocess.Popen, str] | None = None
_lock = threading.Lock()


# -- the server --------------------------------------------------------------------------------------------------------


def _serve(path: str) -> None:
    import importlib
    import select
    import signal

    for name in PRELOAD:
        importlib.import_module(name)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(16)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the supervisors are reaped by the kernel
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    while True:
        ready, _, _ = select.select([listener, sys.stdin], [], [])
        if sys.stdin in ready and not sys.stdin.buffer.read1(1):
            os.unlink(path)  # the test process is gone
            os.rmdir(os.path.dirname(path))
            return
        if listener not in ready:
            continue
        conn, _ = listener.accept()
        head, fds, _, _ = socket.recv_fds(conn, 8, 3)
        (size,) = struct.unpack("!Q", head)
        body = b""
        while len(body) < size:
            body += conn.recv(size - len(body))
        if os.fork() == 0:
            listener.close()
            _supervise(conn, json.loads(body), fds)  # never returns
        conn.close()
        for fd in fds:
            os.close(fd)


def _supervise(conn: socket.socket, req: dict, fds: list[int]) -> None:
    """Fork the command, tell the client its pid, wait, tell it the status."""
    import signal

    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    pid = os.fork()
    if pid == 0:
        conn.close()
        _become_the_command(req, fds)
    for fd in fds:
        os.close(fd)
    conn.sendall(f"{pid}\n".encode())
    _, status = os.waitpid(pid, 0)
    conn.sendall(f"{os.waitstatus_to_exitcode(status)}\n".encode())
    conn.close()
    os._exit(0)


def _become_the_command(req: dict, fds: list[int]) -> None:
    import types

    for i, fd in enumerate(fds):
        os.dup2(fd, i)
    for fd in set(fds) - {0, 1, 2}:
        os.close(fd)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    # the streams a fresh interpreter makes: stdout line-buffered only on a terminal, stderr line-buffered
    sys.stdin = sys.__stdin__ = open(0, closefd=False)
    sys.stdout = sys.__stdout__ = open(1, "w", buffering=1 if os.isatty(1) else -1, closefd=False)
    sys.stderr = sys.__stderr__ = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)
    if req["script"]:  # python SCRIPT ARGS: as `python SCRIPT` runs it, the script's folder first on the path
        import runpy

        script = req["argv"][1]
        sys.argv = list(req["argv"][1:])
        sys.path[0] = os.path.dirname(os.path.abspath(script))
        os._exit(_exit_status(lambda: runpy.run_path(script, run_name="__main__") and None))
    main = types.ModuleType("__main__")
    main.__file__ = req["argv"][0]  # multiprocessing's spawned children start from the entry script
    sys.modules["__main__"] = main
    sys.argv = list(req["argv"])
    from camless_cli.app import main as camless_main

    os._exit(_exit_status(camless_main))


def _exit_status(main) -> int:
    """What the interpreter does with `sys.exit(main())` and at its exit, but the teardown of the modules: in a forked
    copy that teardown writes to every object of the server's heap, which costs ~1 s of copied pages a command."""
    import atexit
    import threading
    import traceback

    try:
        code = main()
    except SystemExit as e:
        code = e.code
    except BaseException:
        traceback.print_exc()
        code = 1
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    threading._shutdown()  # joins the threads that are not daemons, as at exit
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    return (code or 0) & 0xFF


# -- the client --------------------------------------------------------------------------------------------------------


def _start() -> tuple[subprocess.Popen, str] | None:
    import tempfile

    path = os.path.join(tempfile.mkdtemp(prefix="camless-cli-"), "s")
    p = subprocess.Popen(
        [sys.executable, __file__, path], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
    )
    if p.stdout.readline() != b"ready\n":
        p.kill()
        return None
    return p, path


def _server_path() -> str | None:
    global _server
    with _lock:
        if _server is None or _server[0].poll() is not None:
            _server = _start()
        return None if _server is None else _server[1]


def _reader(fd: int, into: list[bytes]) -> threading.Thread:
    def read() -> None:
        with open(fd, "rb", closefd=True) as f:
            into.append(f.read())

    t = threading.Thread(target=read, daemon=True)
    t.start()
    return t


def _decode(b: bytes | None, text: bool) -> str | bytes | None:
    if b is None or not text:
        return b
    return b.decode().replace("\r\n", "\n").replace("\r", "\n")  # subprocess's text mode: universal newlines


def run(
    cmd: list,
    *,
    capture_output: bool = False,
    text: bool = False,
    timeout: float | None = None,
    stdout=None,
    stderr=None,
    cwd=None,
    env: dict | None = None,
) -> subprocess.CompletedProcess:
    """subprocess.run(cmd, ...) for cmd = [CAMLESS, args...] or [sys.executable, SCRIPT.py, args...], from the fork
    server (see the module's docstring); any other cmd goes to subprocess.run."""
    cmd = [str(c) for c in cmd]
    if capture_output:
        stdout = stderr = subprocess.PIPE
    kw = dict(stdout=stdout, stderr=stderr, text=text, timeout=timeout, cwd=cwd, env=env)
    path = None
    script = len(cmd) > 1 and cmd[0] == sys.executable and cmd[1].endswith(".py") and os.path.isfile(cmd[1])
    if (cmd[0] == CAMLESS or script) and env is None and os.environ.get("CAMLESS_TEST_FRESH") != "1":
        path = _server_path()
    if path is None:
        return subprocess.run(cmd, **kw)

    devnull = os.open(os.devnull, os.O_RDWR)
    ours, readers, got = [devnull], {}, {}  # our copies of what the command gets; closed once it has them

    def target(spec, name: str, inherit: int) -> int:
        if spec is None:
            ours.append(os.dup(inherit))  # inherited, as subprocess does
        elif spec == subprocess.DEVNULL:
            return devnull
        elif spec == subprocess.PIPE:
            r, w = os.pipe()
            ours.append(w)
            got[name] = []
            readers[name] = _reader(r, got[name])
        else:
            return spec if isinstance(spec, int) else spec.fileno()
        return ours[-1]

    out_fd = target(stdout, "out", 1)
    err_fd = target(stderr, "err", 2)
    fds = [devnull, out_fd, err_fd]
    body = json.dumps({"argv": cmd, "script": script, "env": dict(os.environ), "cwd": str(cwd or os.getcwd())}).encode()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(path)
        socket.send_fds(sock, [struct.pack("!Q", len(body))], fds)
        sock.sendall(body)
    finally:
        for fd in ours:
            os.close(fd)
    lines = sock.makefile("rb")
    pid = int(lines.readline())
    deadline = None if timeout is None else time.monotonic() + timeout
    sock.settimeout(timeout)
    try:
        code = int(lines.readline())
    except TimeoutError:
        os.kill(pid, 9)
        for t in readers.values():
            t.join(5.0)
        raise subprocess.TimeoutExpired(cmd, timeout) from None
    finally:
        sock.close()
    for t in readers.values():
        t.join(None if deadline is None else max(1.0, deadline - time.monotonic()))
    out = b"".join(got["out"]) if "out" in got else None
    err = b"".join(got["err"]) if "err" in got else None
    return subprocess.CompletedProcess(cmd, code, _decode(out, text), _decode(err, text))


if __name__ == "__main__":
    _serve(sys.argv[1])
