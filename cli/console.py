"""What every command prints with: the stderr console (progress, warnings, errors), the stdout console (tables), a bar."""

from __future__ import annotations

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

err = Console(stderr=True)

__all__ = ["err", "out", "bar", "escape"]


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
