"""`camless export`: the depth and pose+camera nets as ONNX or TorchScript."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from camless_cli.choices import ExportFormat, ExportWhat
from camless_cli.console import check_out_file

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(
    epilog="Examples:\n\n  camless export runs/camless --format onnx --out depth.onnx\n\n"
    "  camless export runs/camless --format torchscript --out camless.pt --what all\n\n"
    "  camless export runs/camless --format weights --out camless_weights.pt   # for camless predict / eval / calibrate"
)
def export(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    format: ExportFormat = typer.Option(
        ..., "--format", help="onnx, torchscript, or weights (for camless predict / eval / calibrate)."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output file (with --what all: _depth and _pose are added).", callback=check_out_file
    ),
    what: ExportWhat = typer.Option(
        ExportWhat.depth, help="depth (disparity + uncertainty), pose (pose + camera) or all."
    ),
) -> None:
    """Export the depth net and/or the pose+camera net for deployment."""
    from camless_wild.export import check_options  # lazy: spares importing cv2, torch
    from camless_wild.export import export as run_export  # lazy: spares importing cv2, torch
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    format, what = format.value, what.value
    check_options(format, what)  # before the model loads
    loaded = load_model(run, "cpu")
    for p in run_export(loaded, format, out, what):
        Console().print(f"wrote {p}")
