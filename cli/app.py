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
    from camless_cli import calibrate, demo, eval, export, info, ingest, kitti, predict, synth, train  # after app

    for m in (info, ingest, synth, train, demo, predict, calibrate, export):
        app.add_typer(m.commands)
    app.add_typer(kitti.group, name="kitti")
    app.add_typer(eval.group, name="eval")


_register()


def _error(msg: str, code: int) -> None:
    console.print(f"[bold red]error:[/] {escape(' '.join(msg.split()))}", highlight=False, soft_wrap=True)
    sys.exit(code)


def main(argv: list[str] | None = None) -> None:
    """Entry point: a CamlessError becomes one line on stderr and exit status 2, and so does a usage error (an unknown
    option, a value of the wrong type or out of range: click's message and where the command's --help is)."""
    try:  # typer >= 0.2x carries its own copy of click
        from typer._click import exceptions as click_errors
    except ImportError:
        from click import exceptions as click_errors

    try:
        rv = app(args=argv, prog_name="camless", standalone_mode=False)
    except CamlessError as e:
        _error(str(e), 2)
    except click_errors.NoArgsIsHelpError as e:  # `camless` or a group alone: its help, as click shows it
        from typer import rich_utils  # lazy: only for this error

        rich_utils.rich_format_error(e)
        sys.exit(e.exit_code)
    except click_errors.UsageError as e:
        where = " (" + " ".join(["camless", *e.ctx.command_path.split()[1:], "--help"]) + ")" if e.ctx else ""
        _error(e.format_message() + where, e.exit_code)
    except click_errors.ClickException as e:
        _error(e.format_message(), e.exit_code)
    except typer.Abort:
        _error("aborted", 1)
    if isinstance(rv, int):  # typer.Exit(code) and ctx.exit(code) come back as their code without standalone_mode
        sys.exit(rv)


if __name__ == "__main__":  # run as a file: use the package module, where the commands are registered
    from camless_cli.app import main as _main

    _main()
