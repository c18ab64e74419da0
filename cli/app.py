"""`camless`: the Typer application and its entry point."""

from __future__ import annotations

import sys

import typer
from rich.console import Console

from camless_wild import CamlessError, __version__

app = typer.Typer(
    name="camless",
    help="Learn monocular depth, pose, uncertainty and camera intrinsics from videos in the wild (CamLessMonoDepth).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
console = Console(stderr=True)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"camless {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(False, "--version", "-V", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """camless: videos from the internet -> a depth model, no camera calibration needed."""


from camless_cli import info as _info  # noqa: E402,F401  (registers commands)
from camless_cli import ingest as _ingest  # noqa: E402,F401
from camless_cli import kitti as _kitti  # noqa: E402,F401
from camless_cli import synth as _synth  # noqa: E402,F401
from camless_cli import train as _train  # noqa: E402,F401
from camless_cli import eval as _eval  # noqa: E402,F401
from camless_cli import demo as _demo  # noqa: E402,F401


def main(argv: list[str] | None = None) -> None:
    """Entry point: a CamlessError becomes one line on stderr and exit status 2."""
    try:
        app(args=argv, prog_name="camless")
    except CamlessError as e:
        msg = " ".join(str(e).split())
        console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":  # run as a file: use the package module, where the commands are registered
    from camless_cli.app import main as _main

    _main()
