"""`camless`: the Typer application and its entry point."""

from __future__ import annotations

import sys

import typer
from rich.console import Console
from rich.markup import escape

from camless_wild import CamlessError, __version__

app = typer.Typer(
    name="camless",
    help="Learn monocular depth, pose, uncertainty and camera intrinsics from videos in the wild (CamLessMonoDepth).",
    no_args_is_help=True,
    add_completion=True,  # camless --install-completion (bash, zsh, fish, PowerShell)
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
    version: bool = typer.Option(
        False, "--version", "-V", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """camless: videos from the internet -> a depth model, no camera calibration needed."""


def _register() -> None:
    """Commands live in their own modules, which never import this one (one direction: app -> commands)."""
    from camless_cli import calibrate, demo, eval, export, info, ingest, kitti, predict, synth, train

    for m in (info, ingest, synth, train, demo, predict, calibrate, export):
        app.add_typer(m.commands)
    app.add_typer(kitti.group, name="kitti")
    app.add_typer(eval.group, name="eval")


_register()


def main(argv: list[str] | None = None) -> None:
    """Entry point: a CamlessError becomes one line on stderr and exit status 2."""
    try:
        app(args=argv, prog_name="camless")
    except CamlessError as e:
        msg = " ".join(str(e).split())
        console.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":  # run as a file: use the package module, where the commands are registered
    from camless_cli.app import main as _main

    _main()
