"""`camless demo`, `camless predict`, `camless calibrate`, `camless export`."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from camless_cli.app import app


@app.command(epilog="Examples:\n\n  camless demo\n\n  camless demo --out demo --steps 2000 --size 320x96")
def demo(
    out: Path = typer.Option(Path("demo"), "--out", "-o", help="Folder for the videos, shards, run, pictures and report.md."),
    steps: int = typer.Option(500, min=1, help="Training steps (500: about 8 minutes in all on 2 CPU cores at 192x64)."),
    size: str = typer.Option("192x64", help="Frame size WxH."),
    frames: int = typer.Option(200, min=10, help="Frames of the training street."),
    seed: int = typer.Option(0),
) -> None:
    """The whole path on a built-in synthetic world: render, ingest, train, evaluate, predict; writes OUT/report.md."""
    from camless_wild.data.frames import parse_size
    from camless_wild.demo import DemoOptions, run_demo

    w, h = parse_size(size)
    console = Console(stderr=True)
    progress = Progress(TextColumn("[bold]train"), BarColumn(), TextColumn("step {task.completed}/{task.total}"),
                        TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                        console=console)
    task = progress.add_task("train", total=steps, loss="-")

    def on_event(kind, d):
        if kind == "step":
            progress.update(task, completed=d["step"], loss="-" if d["loss"] is None else f"{d['loss']:.4f}")
        elif kind == "start":
            progress.start()
        elif kind == "end":
            progress.stop()

    res = run_demo(DemoOptions(out=out, steps=steps, width=w, height=h, frames=frames, seed=seed), say=lambda s: console.print(s),
                   on_event=on_event)
    m = res["metrics"]
    t = Table(title="camless demo: held-out street")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_row("abs_rel (constant depth)", f"{m['abs_rel']:.3f} ({res['constant_abs_rel']:.3f})")
    t.add_row("delta < 1.25", f"{m['delta1']:.3f}")
    if "ate_mean" in m:
        t.add_row("ATE 5-frame", f"{m['ate_mean']:.4f} ± {m['ate_std']:.4f}")
    if "intrinsics" in m:
        k = m["intrinsics"]
        t.add_row("learned fx/W fy/H (truth)", f"{k['fx']['mean']:.3f} {k['fy']['mean']:.3f} ({k['fx']['reference']:.3f} {k['fy']['reference']:.3f})")
    t.add_row("time", f"{res['timings']['total']:.0f} s")
    Console().print(t)
    Console().print(f"report: {res['report']}")


@app.command(epilog="Examples:\n\n  camless predict runs/camless clip.mp4 --out out/\n\n  camless predict runs/camless photos/ --out out/ --scale 5.4")
def predict(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    inputs: List[str] = typer.Argument(..., help="Images, folders or videos."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    scale: float = typer.Option(1.0, help="Multiply the relative depth by this to make it metric (e.g. from a known height)."),
    fps: Optional[float] = typer.Option(None, help="For videos: sample at this rate (default: every frame)."),
    device: Optional[str] = typer.Option(None),
) -> None:
    """Colour-mapped disparity and uncertainty PNGs and depth .npy per frame, at the input resolution; videos also get a
    side-by-side mp4."""
    from camless_wild.eval.inference import load_model
    from camless_wild.predict import predict as run_predict

    loaded = load_model(run, device)
    console = Console(stderr=True)
    res = run_predict(loaded, list(inputs), out, scale, fps,
                      on_item=lambda p, s: console.print(f"{escape(p)}: {escape(s)}", highlight=False))
    Console().print(f"{res['images']} images, {res['videos']} videos ({res['frames']} frames) -> {out}; {res['files']} files"
                    + (f"; {len(res['skipped'])} skipped" if res["skipped"] else ""))
    for s in res["skipped"]:
        console.print(f"[yellow]skipped[/] {escape(s)}")


@app.command(epilog="Example:\n\n  camless calibrate runs/camless dashcam.mp4")
def calibrate(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    video: Path = typer.Argument(..., help="The video whose camera to estimate."),
    fps: float = typer.Option(10.0, help="Sampling rate of frame pairs."),
    fit: bool = typer.Option(False, "--fit", help="Also fit the focal length to this video: feature tracks and a bundle "
                                                  "adjustment over windows of 40 frames (square pixels, centred principal point)."),
    json_path: Optional[Path] = typer.Option(None, "--json"),
    device: Optional[str] = typer.Option(None),
) -> None:
    """The camera's fx, fy, cx, cy in pixels of the original video and normalised: the camera net's, mean ± std over frame
    pairs, and with --fit a test-time fit to the video itself."""
    from camless_wild.calibrate import calibrate_video
    from camless_wild.eval.inference import load_model
    from camless_wild.eval.report import write_json

    loaded = load_model(run, device)
    res = calibrate_video(loaded, video, fps, fit=fit)
    w0, h0 = res["source_size"]
    t = Table(title=f"camera of {video.name} ({w0}x{h0}), {res['n_pairs']} frame pairs")
    for c in ("", "fx", "fy", "cx", "cy"):
        t.add_column(c, justify="right" if c else "left")
    t.add_row("pixels", *[f"{res['pixels'][k]['mean']:.1f} ± {res['pixels'][k]['std']:.1f}" for k in ("fx", "fy", "cx", "cy")])
    t.add_row("normalised", *[f"{res['normalized'][k]['mean']:.4f} ± {res['normalized'][k]['std']:.4f}" for k in ("fx", "fy", "cx", "cy")])
    if "fit" in res and res["fit"]["windows"]:
        fr = res["fit"]
        t.add_row(f"fit, pixels ({len(fr['windows'])} windows)", *[f"{fr['pixels'][k]:.1f}" for k in ("fx", "fy", "cx", "cy")])
        t.add_row("fit, normalised", f"{fr['f_norm']:.4f} ± {fr['f_norm_std']:.4f}", *[f"{fr['normalized'][k]:.4f}" for k in ("fy", "cx", "cy")])
    elif "fit" in res:
        t.add_row("fit", res["fit"].get("reason", "no result"), "", "", "")
    Console().print(t)
    if json_path:
        write_json(json_path, res)


@app.command(epilog="Examples:\n\n  camless export runs/camless --format onnx --out depth.onnx\n\n"
                    "  camless export runs/camless --format torchscript --out camless.pt --what all")
def export(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    format: str = typer.Option(..., "--format", help="onnx or torchscript."),
    out: Path = typer.Option(..., "--out", "-o", help="Output file (with --what all: _depth and _pose are added)."),
    what: str = typer.Option("depth", help="depth (disparity + uncertainty), pose (pose + camera) or all."),
) -> None:
    """Export the depth net and/or the pose+camera net for deployment."""
    from camless_wild.eval.inference import load_model
    from camless_wild.export import FORMATS, WHAT, export as run_export
    from camless_wild.errors import ConfigError

    if format not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, not '{format}'")
    if what not in WHAT:
        raise ConfigError(f"--what must be one of {', '.join(WHAT)}, not '{what}'")
    loaded = load_model(run, "cpu")
    for p in run_export(loaded, format, out, what):
        Console().print(f"wrote {p}")
