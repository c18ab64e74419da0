"""`camless predict`: depth and uncertainty for images, folders and videos."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from camless_cli.choices import Backend
from camless_cli.console import bar, check_out_folder, positive_finite
from camless_wild.errors import DataError

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(
    epilog="Examples:\n\n  camless predict runs/camless clip.mp4 --out out/\n\n  camless predict runs/camless photos/ --out out/ --scale 5.4"
)
def predict(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    inputs: list[str] = typer.Argument(..., help="Images, folders or videos."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder.", callback=check_out_folder),
    scale: float = typer.Option(
        1.0,
        help="Multiply the relative depth by this to make it metric (e.g. from a known height).",
        callback=positive_finite,
    ),
    fps: Optional[float] = typer.Option(
        None, help="For videos: sample at this rate (default: every frame).", callback=positive_finite
    ),
    save: str = typer.Option(
        "disp,unc,depth",
        help="What to write per frame: disp (PNG), unc (uncertainty PNG), depth (float16 .npy; one [N,H,W] array per video).",
    ),
    device: Optional[str] = typer.Option(None, help="cpu, cuda, cuda:N or mps (default: cuda when available)."),
    backend: Backend = typer.Option(
        Backend.auto, help="auto (onnxruntime on the CPU when installed, else torch), torch, onnxruntime."
    ),
) -> None:
    """Colour-mapped disparity and uncertainty PNGs and relative depth per image or frame, at the input resolution, and a
    side-by-side picture (images) or mp4 (videos) of input, disparity and uncertainty."""
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch
    from camless_wild.predict import parse_save  # lazy: spares importing av, cv2, torch
    from camless_wild.predict import predict as run_predict  # lazy: spares importing av, cv2, torch

    keys = parse_save(save)
    loaded = load_model(run, device)
    used = loaded.use_backend(backend.value)
    console = Console(stderr=True)
    console.print(f"depth net on {used} ({loaded.device})", highlight=False)
    progress, task = bar("predict", None)
    progress.update(task, description="predict")

    def on_frame(name: str, done: int, expected: int) -> None:
        progress.update(task, completed=done, total=expected or None)

    def on_item(
        p: str, status: str
    ) -> None:  # the bar keeps the item's count: the last line a log shows is the last video's
        progress.console.print(f"{escape(p)}: {escape(status)}", highlight=False, soft_wrap=True)

    with progress:
        res = run_predict(loaded, list(inputs), out, scale, fps, keys, on_item=on_item, on_frame=on_frame)
    Console().print(
        f"{res['images']} images, {res['videos']} videos ({res['frames']} frames) -> {out}; {res['files']} files"
        + (f"; {len(res['skipped'])} skipped" if res["skipped"] else "")
    )
    for s in res["skipped"]:
        console.print(f"[yellow]skipped[/] {escape(s)}", soft_wrap=True)
    if res["files"] == 0:
        raise DataError(f"nothing predicted: none of the {len(inputs)} input(s) could be read (skipped above)")
