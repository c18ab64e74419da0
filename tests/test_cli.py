"""The installed `camless` command: version, help, and the one-line error contract."""

import subprocess
import sys
from pathlib import Path

import cli_runner

from camless_wild import __version__

CAMLESS = str(Path(sys.executable).with_name("camless"))


def run(*args: str, **kw) -> subprocess.CompletedProcess:
    return cli_runner.run([CAMLESS, *args], capture_output=True, text=True, timeout=120, **kw)


def test_version_and_help():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"camless {__version__}"
    r = run("--help")
    assert r.returncode == 0 and "Usage" in r.stdout and "info" in r.stdout


def test_the_fork_server_runs_a_command_as_a_fresh_interpreter_does(tmp_path):
    """tests/cli_runner.py (the suite's commands, forked from a process that imported the libraries): the same status,
    stdout and stderr as the installed command in a fresh interpreter; a timeout kills the command."""
    import time

    for args in (
        ["--version"],
        ["no-such-command"],
        ["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")],
    ):
        forked = cli_runner.run([CAMLESS, *args], capture_output=True, text=True, timeout=120)
        fresh = subprocess.run([CAMLESS, *args], capture_output=True, text=True, timeout=120)
        assert (forked.returncode, forked.stdout, forked.stderr) == (fresh.returncode, fresh.stdout, fresh.stderr), args
    t0 = time.monotonic()
    try:
        cli_runner.run([CAMLESS, "demo", "--out", str(tmp_path / "demo")], capture_output=True, timeout=1)
    except subprocess.TimeoutExpired:
        assert time.monotonic() - t0 < 30
    else:
        raise AssertionError("the demo finished within 1 s")


def test_the_cli_starts_without_torch():
    """--help, completion and argument errors need no networks: the CLI imports torch only inside a command that runs
    (camless --help took 3.2 s when it did, 0.2 s now). The library's names are the ones the networks implement."""
    code = "import sys, camless_cli.app; print(sorted(m for m in ('torch', 'torchvision', 'cv2', 'h5py') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    from camless_wild import options
    from camless_wild.networks.encoders import ENCODERS

    assert tuple(ENCODERS) == options.ENCODERS


def test_ingest_of_a_plain_video_never_imports_torch(tmp_path):
    """Ingest decodes, filters and writes: importing torch (~1.6 s, in every pool worker too) is for synthetic sidecars."""
    from helpers import encode_mp4, moving_texture

    video = tmp_path / "street.mp4"
    encode_mp4(video, moving_texture(12, 320, 96, speed=5.0))
    code = (
        "import sys; from camless_cli.app import main; sys.argv = ['camless', 'ingest', sys.argv[1], '--out', sys.argv[2]]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('torch', 'torchvision') if m in sys.modules))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(video), str(tmp_path / "out")], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "[]", r.stdout + r.stderr
    assert list((tmp_path / "out" / "shards").glob("*.h5")), r.stdout + r.stderr  # it did ingest


def test_ingest_json_to_every_stdout(tmp_path):
    """`ingest --json -` with stdout a file, a pipe and /dev/null (the first run ingests, the others resume)."""
    from helpers import encode_mp4, json_on_every_stdout, moving_texture

    video = tmp_path / "street.mp4"
    encode_mp4(video, moving_texture(12, 320, 96, speed=5.0))
    cmd = [
        CAMLESS,
        "ingest",
        str(video),
        "--out",
        str(tmp_path / "out"),
        "--size",
        "320x96",
        "--calibrate",
        "off",
        "--json",
        "-",
    ]
    summary = json_on_every_stdout(cmd, tmp_path)
    assert summary["ok"] == 1 and summary["sources"] == 1 and summary["manifest"].endswith("manifest.csv")


def test_info_lists_engines():
    r = run("info")
    assert r.returncode == 0, r.stderr
    assert "torch" in r.stdout and "resnext50_32x4d" in r.stdout


def test_usage_errors_are_one_line_and_exit_2():
    """An unknown command or option, a value of the wrong type or not among the choices, an extra argument: one line
    `error: ...` naming where the --help is (click's own display is a box of five or six lines)."""
    for args, says in (
        (["no-such-command"], "error: No such command 'no-such-command'. (camless --help)"),
        (["train", "--workers", "abc"], "error: Invalid value for '--workers'"),
        (["ingest", "x", "--executor", "bogus"], "'bogus' is not one of 'local', 'dask'. (camless ingest --help)"),
        (["info", "extra"], "error: Got unexpected extra argument(s) (extra) (camless info --help)"),
        (["train", "--no-such-option"], "error: No such option: --no-such-option"),
    ):
        r = run(*args)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and says in lines[0], (args, r.stderr)
    r = run()  # no command: the help, as before
    assert r.returncode == 2 and "Usage: camless" in r.stdout + r.stderr


def test_camless_error_is_one_line_and_exit_2():
    code = (
        "from camless_cli.app import app, main\n"
        "from camless_wild.errors import DataError\n"
        "from camless_cli.console import err\n"
        "@app.command()\n"
        "def boom():\n"
        "    err.print('[yellow]skipped[/] /data/' + 'deep/' * 30 + 'y.jpg: not a readable image')\n"
        "    raise DataError('shard /data/' + 'deep/' * 30 + 'x.h5 is corrupt; delete it and rerun ingest')\n"
        "main(['boom'])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    # one line however long (rich folds at 80 columns off a terminal: a path cut in two cannot be grepped or pasted)
    assert lines == [
        "skipped /data/" + "deep/" * 30 + "y.jpg: not a readable image",
        "error: shard /data/" + "deep/" * 30 + "x.h5 is corrupt; delete it and rerun ingest",
    ], r.stderr
    assert "Traceback" not in r.stderr


def test_module_entry_points_register_every_command():
    # torchrun launches `-m camless_cli train ...`; both module forms must see the commands
    for mod in ("camless_cli", "camless_cli.app"):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "train" in r.stdout and "ingest" in r.stdout, (mod, r.stdout[-500:])


def test_messages_keep_square_brackets(tmp_path):
    """Rich markup would eat '[dashcam]' and '[dask]': the error line is printed escaped."""
    run_dir = tmp_path / "drive [dashcam]"
    r = run("eval", "kitti-eigen", str(run_dir), "--kitti", str(tmp_path))
    assert r.returncode == 2 and "drive [dashcam]" in r.stderr, r.stderr


def test_device_is_checked_for_every_command(tmp_path):
    import pytest
    import torch

    from camless_wild.device import resolve_device
    from camless_wild.errors import CamlessError

    assert resolve_device("cpu").type == "cpu" and resolve_device(None).type in ("cpu", "cuda")
    for bad in ("gpu", "cuda:x", "tpu"):
        with pytest.raises(CamlessError, match="--device must be one of cpu, cuda, cuda:N, mps"):
            resolve_device(bad)
    missing = "cuda:99" if torch.cuda.is_available() else "cuda"
    with pytest.raises(CamlessError, match="CUDA GPU"):
        resolve_device(missing)
    # the CLI contract: train refuses before it reads any data (before: trained on the CPU silently)
    r = run("train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r"), "--device", "gpu")
    assert r.returncode == 2 and "--device must be one of" in r.stderr and r.stderr.count("error:") == 1, r.stderr


def test_json_to_stdout_and_the_atomic_writer_keeps_special_files(tmp_path):
    import os
    import stat
    import threading

    import pytest
    from helpers import dev_stdout_state, json_on_every_stdout

    from camless_wild.errors import ConfigError
    from camless_wild.io import write_text_atomic

    facts = json_on_every_stdout([CAMLESS, "info", "--json", "-"], tmp_path)  # the table goes to stderr
    assert facts["camless"] == __version__
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(open(fifo).read()))
    reader.start()
    write_text_atomic(fifo, '{"a": 1}\n')  # a temp file renamed over it would replace the pipe
    reader.join(timeout=10)
    assert got == ['{"a": 1}\n'] and stat.S_ISFIFO(os.stat(fifo).st_mode)
    write_text_atomic(tmp_path / "f.json", "x")
    assert (tmp_path / "f.json").read_text() == "x" and not list(tmp_path.glob("*.tmp*"))
    # a symlink is written through: its target gets the bytes, the link stays a link
    (tmp_path / "real").mkdir()
    link = tmp_path / "link.json"
    link.symlink_to(tmp_path / "real" / "target.json")
    write_text_atomic(link, "through")
    assert link.is_symlink() and (tmp_path / "real" / "target.json").read_text() == "through"
    assert not list(tmp_path.glob("*.tmp*")) and not list((tmp_path / "real").glob("*.tmp*"))
    # system paths and folders are refused, and nothing under /dev changes
    before = dev_stdout_state()
    for bad in ("/dev/stdout", "/proc/self/fd/1", "/dev/null"):
        with pytest.raises(ConfigError, match="system path"):
            write_text_atomic(bad, "no")
    sneaky = tmp_path / "to_stdout"
    sneaky.symlink_to("/dev/stdout")
    with pytest.raises(ConfigError, match="system path"):
        write_text_atomic(sneaky, "no")
    (tmp_path / "devlink").symlink_to("/dev")
    with pytest.raises(ConfigError, match="system path"):
        write_text_atomic(tmp_path / "devlink" / "stdout", "no")
    with pytest.raises(ConfigError, match="is a folder"):
        write_text_atomic(tmp_path / "real", "no")
    assert dev_stdout_state() == before
    for cmd in ("info", "ingest", "calibrate"):  # refused before any work
        args = [cmd, "--json", "/dev/stdout"] + (
            [str(tmp_path / "f.json"), "--out", str(tmp_path / "o")] if cmd == "ingest" else []
        )
        args += [str(tmp_path / "f.json")] if cmd == "calibrate" else []
        r = run(*args)
        assert r.returncode == 2 and r.stderr.count("error:") == 1 and "--json - for standard output" in r.stderr, (
            r.stderr
        )
    assert dev_stdout_state() == before and not (tmp_path / "o").exists()


def test_an_output_path_blocked_by_a_file_or_a_system_path_is_one_line_before_any_work(tmp_path):
    """--out FOLDER and --out / --json FILE are checked before the command works: a file where a folder must be (the
    output itself, or a folder above it) and a system path are one `error:` line, exit 2, nothing written."""
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for args in (
        ["info", "--json", str(blocker / "x.json")],
        ["synth", "--out", str(blocker)],
        ["synth", "--out", str(blocker / "sub")],
        ["ingest", str(tmp_path / "none.mp4"), "--out", "/proc/camless-test"],
        ["train", "--data", str(tmp_path), "--out", str(blocker)],
        ["export", str(tmp_path), "--format", "weights", "--out", str(blocker / "w.pt")],
        ["kitti", "export-gt", str(tmp_path), "--out", "/proc/x.npz"],
    ):
        r = run(*args)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: will not write"), (args, r.stderr)
    assert blocker.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_numbers_no_command_can_use_are_one_line_before_any_work(tmp_path):
    """NaN, inf, zero or negative where a rate, a scale or a learning rate must be positive (NaN learning rates trained
    NaN weights, exit 0), a synthetic camera or name that cannot be: one `error:` line, exit 2, nothing written."""
    out = tmp_path / "o"
    for args, says in (
        (["calibrate", str(tmp_path / "v.mp4"), "--fps", "inf"], "--fps must be a positive finite number"),
        (["predict", str(tmp_path), "x.jpg", "--out", str(out), "--scale", "nan"], "--scale must be a positive"),
        (["predict", str(tmp_path), "x.mp4", "--out", str(out), "--fps", "-1"], "--fps must be a positive"),
        (["ingest", str(tmp_path / "v.mp4"), "--out", str(out), "--fps", "inf"], "--fps must be a positive"),
        (["train", "--data", str(tmp_path), "--out", str(out), "--lr", "nan"], "--lr must be a positive finite"),
        (["train", "--data", str(tmp_path), "--out", str(out), "--camera-lr", "inf"], "--camera-lr must be"),
        (["synth", "--out", str(out), "--fx", "0"], "--fx must be f/W"),
        (["synth", "--out", str(out), "--fps", "-1"], "--fps must be a frame rate"),
        (["synth", "--out", str(out), "--name", "../escape"], "--name is a file stem inside --out"),
        (["eval", "kitti-odom", str(tmp_path), "--odom", str(tmp_path), "--seq", "ab,,"], "--seq is a comma-sep"),
    ):
        r = run(*args)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and says in lines[0], (args, r.stderr)
    assert list(tmp_path.iterdir()) == []


def test_every_function_local_import_says_why_it_is_not_at_the_top():
    """An import inside a function is there to keep a heavy library (torch, cv2, h5py, pycolmap...) out of a command's
    start, or is a fallback in a try: every one carries its reason as a comment on its line, or sits in a try."""
    import ast

    root = Path(__file__).resolve().parents[1]
    bare = []
    for path in sorted([*(root / "camless_wild").rglob("*.py"), *(root / "cli").rglob("*.py")]):
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        for fn in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            tries = [t for t in ast.walk(fn) if isinstance(t, ast.Try)]
            tried = {id(s) for t in tries for b in (*t.body, *t.handlers) for s in ast.walk(b)}
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in tried:
                    if "#" not in "".join(lines[node.lineno - 1 : node.end_lineno]):
                        bare.append(f"{path.relative_to(root)}:{node.lineno}: {lines[node.lineno - 1].strip()}")
    assert not bare, "\n".join(sorted(set(bare)))
