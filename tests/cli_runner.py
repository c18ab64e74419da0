"""`camless` commands for the tests, each in a real process of its own, forked from a server that has imported the
libraries once. Importing torch, cv2, h5py, av and pycolmap costs a fresh interpreter 2.5-5 s of CPU on the build
machine, and the suite runs about a hundred commands.

`run(cmd, ...)` takes what `subprocess.run` takes, for a `cmd` that starts with the installed `camless` (or is
`[sys.executable, SCRIPT.py, ...]`, a benchmark script, run as `python SCRIPT.py` runs it). It returns a
`subprocess.CompletedProcess`. The command runs as the installed entry point runs it: `camless_cli.app.main` with the
test's argv, environment and working folder, the entry script's folder first on sys.path, its own stdin (/dev/null),
stdout and stderr (pipes, the file given, or /dev/null), made as a fresh interpreter makes them (encoding, errors,
buffering, PYTHONUNBUFFERED). It exits as the interpreter would (threads joined, atexit, Python's and C's streams
flushed; only the modules' teardown is left out) and with its own status; a signal gives a negative returncode, as
with subprocess. Spawned children (pools, Dask) start from the entry script, as they would under the real command.

A fresh interpreter runs the command instead when `env` is given (what it changes, e.g. PYTHONPATH, acts at import
time), when CAMLESS_TEST_FRESH=1, or when the server cannot start (or printed anything while importing). Tests that
check what a fresh process imports, or that kill a command, start it with subprocess themselves.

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
    "camless_wild.train.trainer", "camless_wild.inference", "camless_wild.data.ingest", "camless_wild.camera.selfcalib",
    "camless_wild.calibrate", "camless_wild.eval.protocols", "camless_wild.demo", "camless_wild.export",
    "camless_wild.predict", "camless_wild.data.kitti.prepare",
)  # fmt: skip
START_SECONDS = 120

_server: tuple[subprocess.Popen, str] | bool | None = None  # False: it could not start, use fresh interpreters
_lock = threading.Lock()


# -- the server --------------------------------------------------------------------------------------------------------


def _flush_c_stdio() -> None:
    import ctypes

    ctypes.CDLL(None).fflush(None)


def _serve(path: str) -> None:
    import importlib
    import select
    import signal

    for name in PRELOAD:
        importlib.import_module(name)
    _flush_c_stdio()  # nothing of the imports may reach a command's streams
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
        req, fds = _receive(conn)
        if req is not None and os.fork() == 0:
            code = 1
            try:
                listener.close()
                code = _supervise(conn, req, fds)
            finally:
                os._exit(code)  # never back into the server's loop
        conn.close()
        for fd in fds:
            os.close(fd)


def _receive(conn: socket.socket) -> tuple[dict | None, list[int]]:
    head, fds, _, _ = socket.recv_fds(conn, 8, 3)
    if len(head) < 8:
        return None, fds
    (size,) = struct.unpack("!Q", head)
    body = b""
    while len(body) < size:
        chunk = conn.recv(size - len(body))
        if not chunk:
            return None, fds  # the client went away mid-request
        body += chunk
    return json.loads(body), fds


def _supervise(conn: socket.socket, req: dict, fds: list[int]) -> int:
    """Fork the command, tell the client its pid, wait, tell it the status."""
    import signal

    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            conn.close()
            code = _become_the_command(req, fds)
        except BaseException:
            import traceback

            traceback.print_exc()
        finally:
            os._exit(code)
    for fd in fds:
        os.close(fd)
    try:
        conn.sendall(f"{pid}\n".encode())
        _, status = os.waitpid(pid, 0)
        conn.sendall(f"{os.waitstatus_to_exitcode(status)}\n".encode())
    except OSError:  # the client gave up (a timeout): it killed the command
        pass
    return 0


def _streams(fds: list[int], env: dict) -> None:
    """stdin, stdout and stderr on fds 0-2 as a fresh interpreter with `env` makes them: the server's encoding and errors
    (the same locale), stdout line-buffered only on a terminal, stderr line-buffered, both unbuffered under
    PYTHONUNBUFFERED."""
    import io

    for i, fd in enumerate(fds):
        os.dup2(fd, i)
    for fd in set(fds) - {0, 1, 2}:
        os.close(fd)
    unbuffered = bool(env.get("PYTHONUNBUFFERED"))

    def text(fd: int, like, line: bool):
        mode = "rb" if fd == 0 else "wb"
        raw = open(fd, mode, buffering=0 if unbuffered and fd else -1, closefd=False)
        write_through = unbuffered and fd > 0
        return io.TextIOWrapper(
            raw, encoding=like.encoding, errors=like.errors, line_buffering=line and not write_through,
            write_through=write_through,
        )  # fmt: skip

    sys.stdin = sys.__stdin__ = text(0, sys.__stdin__, False)
    sys.stdout = sys.__stdout__ = text(1, sys.__stdout__, os.isatty(1))
    sys.stderr = sys.__stderr__ = text(2, sys.__stderr__, True)


def _become_the_command(req: dict, fds: list[int]) -> int:
    import types

    _streams(fds, req["env"])
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    if "numpy" in sys.modules:  # a fresh interpreter seeds numpy's global generator from the OS
        sys.modules["numpy"].random.seed()
    if req["script"]:  # python SCRIPT ARGS: as `python SCRIPT` runs it, the script's folder first on the path
        import runpy

        script = req["argv"][1]
        sys.argv = list(req["argv"][1:])
        sys.path[0] = os.path.dirname(os.path.abspath(script))
        return _exit_status(lambda: runpy.run_path(script, run_name="__main__") and None)
    main = types.ModuleType("__main__")
    main.__file__ = req["argv"][0]  # multiprocessing's spawned children start from the entry script
    sys.modules["__main__"] = main
    sys.argv = list(req["argv"])
    sys.path[0] = os.path.dirname(req["argv"][0])  # a console script's folder, as for the installed command
    from camless_cli.app import main as camless_main

    return _exit_status(camless_main)


def _exit_status(main) -> int:
    """What the interpreter does with `sys.exit(main())` and at its exit, but the teardown of the modules: in a forked
    copy that teardown writes to every object of the server's heap, which costs ~1 s of copied pages a command."""
    import atexit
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
    _flush_c_stdio()  # what native code printed: os._exit skips libc's exit()
    return (code or 0) & 0xFF


# -- the client --------------------------------------------------------------------------------------------------------


def _start() -> tuple[subprocess.Popen, str] | bool:
    """The server, or False when it cannot start or prints anything but "ready" (its imports would differ from a fresh
    command's)."""
    import select
    import shutil
    import tempfile

    folder = tempfile.mkdtemp(prefix="camless-cli-")
    p = subprocess.Popen(
        [sys.executable, __file__, os.path.join(folder, "s")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    ready = select.select([p.stdout], [], [], START_SECONDS)[0] and p.stdout.readline() == b"ready\n"
    if ready and not select.select([p.stderr], [], [], 0)[0]:
        p.stderr.close()  # nothing printed while importing; a later write fails with EPIPE, as on a closed terminal
        return p, os.path.join(folder, "s")
    p.kill()
    p.wait()
    for f in (p.stdin, p.stdout, p.stderr):
        if not f.closed:
            f.close()
    shutil.rmtree(folder, ignore_errors=True)
    return False


def _server_path() -> str | None:
    global _server
    with _lock:
        if _server is None or (_server and _server[0].poll() is not None):
            _server = _start()
        return _server[1] if _server else None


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


def _number(line: bytes, cmd: list[str]) -> int:
    if not line.strip():
        raise RuntimeError(f"the fork server went away while running {cmd}; CAMLESS_TEST_FRESH=1 runs without it")
    return int(line)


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
    err_fd = out_fd if stderr == subprocess.STDOUT else target(stderr, "err", 2)
    body = json.dumps({"argv": cmd, "script": script, "env": dict(os.environ), "cwd": str(cwd or os.getcwd())}).encode()
    deadline = None if timeout is None else time.monotonic() + timeout
    pid = None

    def output() -> tuple[bytes | None, bytes | None]:
        return tuple(b"".join(got[k]) if k in got else None for k in ("out", "err"))

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        try:
            sock.connect(path)
            socket.send_fds(sock, [struct.pack("!Q", len(body))], [devnull, out_fd, err_fd])
            sock.sendall(body)
        finally:
            for fd in ours:
                os.close(fd)
        sock.settimeout(timeout)
        with sock.makefile("rb") as lines:
            try:
                pid = _number(lines.readline(), cmd)
                if deadline is not None:
                    sock.settimeout(max(0.01, deadline - time.monotonic()))
                code = _number(lines.readline(), cmd)
            except BaseException as e:  # a timeout, or the test interrupted: the command goes too, as with subprocess
                if pid is not None:
                    os.kill(pid, 9)
                for t in readers.values():
                    t.join(5.0)
                if isinstance(e, TimeoutError):
                    raise subprocess.TimeoutExpired(cmd, timeout, *output()) from None
                raise
    for t in readers.values():
        t.join(None if deadline is None else max(1.0, deadline - time.monotonic()))
        if t.is_alive():  # a child of the command still holds the pipe
            raise subprocess.TimeoutExpired(cmd, timeout, *output())
    out, err = output()
    return subprocess.CompletedProcess(cmd, code, _decode(out, text), _decode(err, text))


if __name__ == "__main__":
    _serve(sys.argv[1])
