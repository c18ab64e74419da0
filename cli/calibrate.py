"""`camless calibrate`: the camera of a video nobody calibrated."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from camless_cli.console import emit, err, escape

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(epilog="Example:\n\n  camless calibrate runs/camless dashcam.mp4")
def calibrate(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    video: Path = typer.Argument(..., help="The video whose camera to estimate."),
    fps: float = typer.Option(10.0, help="Sampling rate of frame pairs."),
    fit: bool = typer.Option(
        False,
        "--fit",
        help="Also fit the focal length to this video: feature tracks and a bundle "
        "adjustment over windows of 40 frames (square pixels, centred principal point).",
    ),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the result as JSON (- for stdout)."),
    device: Optional[str] = typer.Option(None),
) -> None:
    """The camera's fx, fy, cx, cy in pixels of the original video and normalised: the camera net's, mean ± std over frame
    pairs, and with --fit a test-time fit to the video itself."""
    from camless_wild.calibrate import calibrate_video
    from camless_wild.inference import load_model

    loaded = load_model(run, device)
    res = calibrate_video(loaded, video, fps, fit=fit)
    w0, h0 = res["source_size"]
    t = Table(title=f"camera of {video.name} ({w0}x{h0}), {res['n_pairs']} frame pairs")
    for c in ("", "fx", "fy", "cx", "cy"):
        t.add_column(c, justify="right" if c else "left")
    t.add_row(
        "pixels", *[f"{res['pixels'][k]['mean']:.1f} ± {res['pixels'][k]['std']:.1f}" for k in ("fx", "fy", "cx", "cy")]
    )
    t.add_row(
        "normalised",
        *[f"{res['normalized'][k]['mean']:.4f} ± {res['normalized'][k]['std']:.4f}" for k in ("fx", "fy", "cx", "cy")],
    )
    if "fit" in res and res["fit"]["windows"]:
        fr = res["fit"]
        t.add_row(
            f"fit, pixels ({fr['n_determined']} of {len(fr['windows'])} windows determined)",
            *[f"{fr['pixels'][k]:.1f}" for k in ("fx", "fy", "cx", "cy")],
        )
        t.add_row(
            "fit, normalised",
            f"{fr['f_norm']:.4f} ± {fr['f_norm_std']:.4f}",
            *[f"{fr['normalized'][k]:.4f}" for k in ("fy", "cx", "cy")],
        )
    elif "fit" in res:
        t.add_row("fit", res["fit"].get("reason", "no result"), "", "", "")
    emit(res, json_path, [t])
    if res.get("fit", {}).get("warning"):
        err.print(f"[yellow]warning:[/] {escape(res['fit']['warning'])}")
