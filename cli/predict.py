"""`camless predict`: depth and uncertainty for images, folders and videos."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(
    epilog="Examples:\n\n  camless predict runs/camless clip.mp4 --out out/\n\n  camless predict runs/camless photos/ --out out/ --scale 5.4"
)
def predict(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    inputs: list[str] = typer.Argument(..., help="Images, folders or videos."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    scale: float = typer.Option(
        1.0, help="Multiply the relative depth by this to make it metric (e.g. from a known height)."
    ),
    fps: Optional[float] = typer.Option(None, help="For videos: sample at this rate (default: every frame)."),
    device: Optional[str] = typer.Option(None),
) -> None:
    """Colour-mapped disparity and uncertainty PNGs and depth .npy per frame, at the input resolution; videos also get a
    side-by-side mp4."""
    from camless_wild.inference import load_model
    from camless_wild.predict import predict as run_predict

    loaded = load_model(run, device)
    console = Console(stderr=True)
    res = run_predict(
        loaded,
        list(inputs),
        out,
        scale,
        fps,
        on_item=lambda p, s: console.print(f"{escape(p)}: {escape(s)}", highlight=False),
    )
    Console().print(
        f"{res['images']} images, {res['videos']} videos ({res['frames']} frames) -> {out}; {res['files']} files"
        + (f"; {len(res['skipped'])} skipped" if res["skipped"] else "")
    )
    for s in res["skipped"]:
        console.print(f"[yellow]skipped[/] {escape(s)}")
