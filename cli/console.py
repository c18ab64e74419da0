"""What every command prints with: the stderr console (progress, warnings, errors), the stdout console (tables), a bar."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from camless_wild.errors import ConfigError
from camless_wild.io import output_folder, output_target

err = Console(stderr=True, soft_wrap=True)  # a long path in a message stays on one line (logs are grepped)

__all__ = ["err", "out", "bar", "escape", "emit", "write_result", "json_to_stdout", "json_option"]


def out() -> Console:
    """stdout; wide when it is not a terminal, so tables written to files and pipes are not folded."""
    c = Console()
    return c if c.is_terminal else Console(width=160)


def bar(label: str, total: int | None, *columns: ProgressColumn) -> tuple[Progress, int]:
    """A progress bar on stderr: label, bar, done/total (or the given columns), elapsed, ETA."""
    cols = columns or (MofNCompleteColumn(),)
    p = Progress(
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        *cols,
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=err,
    )
    return p, p.add_task(label, total=total)


def _check_json_path(value):
    """--json is checked before any work: `-` (stdout) or a path the atomic writer accepts (camless_wild.io)."""
    if value is not None and str(value) != "-":
        try:
            check_out_file(value)
        except ConfigError as e:
            raise ConfigError(f"{e}, or --json - for standard output") from None
    return value


def check_out_folder(value):
    """--out FOLDER is checked before any work (camless_wild.io.output_folder): not a file, not a system path."""
    if value is not None:
        output_folder(value)
    return value


def positive_finite(ctx, param, value):
    """A number option that must be positive and finite (a rate, a scale): ConfigError otherwise (NaN, inf, 0, < 0)."""

    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{param.opts[0]} must be a positive finite number, not {value}")
    return value


def check_out_file(value):
    """--out FILE is checked before any work: a path the atomic writer accepts (camless_wild.io.output_target)."""
    if value is not None:
        output_target(value)
    return value


def json_option(what: str = "the result"):
    """The --json option of every command that has one."""

    return typer.Option(
        None, "--json", help=f"Write {what} as JSON to this file (- for stdout).", callback=_check_json_path
    )


def json_to_stdout(json_path) -> bool:
    """Whether --json names standard output (`-`)."""
    return json_path is not None and str(json_path) == "-"


def write_result(result: dict, json_path) -> None:
    """With --json -, the JSON document on the process's own stdout (a file, a pipe or /dev/null alike); with --json FILE,
    written atomically there."""

    from camless_wild.eval.report import json_text, write_json  # lazy: spares importing cv2

    if json_to_stdout(json_path):
        sys.stdout.write(json_text(result))
        sys.stdout.flush()
    elif json_path is not None:
        write_json(Path(json_path), result)


def emit(result: dict, json_path, tables: list) -> None:
    """Tables to stdout and, with --json FILE, the result as JSON there; with --json -, the JSON alone on stdout (the
    tables go to stderr), so `camless ... --json - | jq` works."""
    to_stdout = json_to_stdout(json_path)
    for t in tables:
        (err if to_stdout else out()).print(t)
    write_result(result, json_path)
    if json_path is not None and not to_stdout:
        out().print(f"results -> {json_path}")
