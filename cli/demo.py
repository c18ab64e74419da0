"""`camless demo`: the whole path on the built-in synthetic world, with a report."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from camless_cli.choices import CameraMode, CameraModel
from camless_cli.console import check_out_folder

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(epilog="Examples:\n\n  camless demo\n\n  camless demo --out demo --steps 2000 --size 320x96")
def demo(
    out: Path = typer.Option(
        Path("demo"),
        "--out",
        "-o",
        help="Folder for the videos, shards, run, pictures and report.md.",
        callback=check_out_folder,
    ),
    steps: int = typer.Option(
        500,
        min=1,
        help="Training steps (500: 5-6 minutes of training at 192x64 on 2 slow CPU cores, measured; the demo 7.5-9 in all).",
    ),
    size: str = typer.Option("192x64", help="Training size WxH."),
    frames: int = typer.Option(200, min=10, help="Frames of the training street."),
    seed: int = typer.Option(0),
    camera: CameraMode = typer.Option(
        CameraMode.video,
        help="video: the street is rendered at 640x192, its camera self-calibrated at ingest and used in training; "
        "net: the paper's camera net learns K; given: the true K.",
    ),
    camera_model: CameraModel = typer.Option(
        CameraModel.free,
        help="--camera net: free (the paper: fx, fy, learned principal point) or square (one focal length, centred).",
    ),
    automask: bool = typer.Option(
        False,
        "--automask/--no-automask",
        help="monodepth2's auto-masking (off in the demo: its street has no static frames; on in camless train).",
    ),
) -> None:
    """The whole path on a built-in synthetic world: render, ingest, train, evaluate, predict; writes OUT/report.md."""
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2
    from camless_wild.demo import DemoOptions, run_demo  # lazy: spares importing cv2

    w, h = parse_size(size)
    console = Console(stderr=True)
    progress = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        TextColumn("step {task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
    )
    task = progress.add_task("train", total=steps, loss="-")

    def on_event(kind, d):
        if kind == "step":
            progress.update(task, completed=d["step"], loss="-" if d["loss"] is None else f"{d['loss']:.4f}")
        elif kind == "start":
            progress.start()
        elif kind == "end":
            progress.stop()

    res = run_demo(
        DemoOptions(
            out=out,
            steps=steps,
            width=w,
            height=h,
            frames=frames,
            seed=seed,
            camera=camera.value,
            camera_model=camera_model.value,
            principal_point="learned" if camera_model.value == "free" else "centre",
            automask=automask,
        ),
        say=lambda s: console.print(s),
        on_event=on_event,
    )
    m = res["metrics"]
    t = Table(title="camless demo: held-out street")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_row("abs_rel (constant depth)", f"{m['abs_rel']:.3f} ({res['constant_abs_rel']:.3f})")
    t.add_row("delta < 1.25", f"{m['delta1']:.3f}")
    if "ate_mean" in m:
        t.add_row("ATE 5-frame", f"{m['ate_mean']:.4f} ± {m['ate_std']:.4f}")
    k = res.get("intrinsics")
    if k:
        t.add_row(
            ("self-calibrated" if camera.value == "video" else "learned" if camera.value == "net" else "given")
            + " fx/W fy/H (truth)",
            f"{k['fx']['mean']:.3f} {k['fy']['mean']:.3f} ({k['fx']['reference']:.3f} {k['fy']['reference']:.3f})",
        )
    t.add_row("time", f"{res['timings']['total']:.0f} s")
    Console().print(t)
    Console().print(f"report: {res['report']}")
