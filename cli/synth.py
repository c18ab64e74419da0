"""`camless synth`: render the procedural driving world to an mp4 plus its ground truth."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from camless_cli.console import check_out_folder
from camless_wild.world.synth import SynthConfig, file_stem, write_synthetic

commands = typer.Typer()  # registered by camless_cli.app


@commands.command(
    epilog="Examples:\n\n  camless synth --out data/synth --frames 200 --size 192x64 --seed 0\n\n"
    "  camless synth --out data/synth --size 640x192 --fx 0.9 --k1 -0.25 --bonnet 0.15 --overlay\n\n"
    "  camless ingest data/synth --out data/synthetic --size 192x64"
)
def synth(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Folder for <name>.mp4 and <name>.npz.", callback=check_out_folder
    ),
    frames: int = typer.Option(100, min=3, help="Number of frames."),
    size: str = typer.Option("192x64", help="Frame size WxH."),
    seed: int = typer.Option(0, help="World and trajectory seed: the same seed gives the same world."),
    fps: float = typer.Option(10.0, help="Frame rate of the video."),
    fx: float = typer.Option(0.70, help="Focal length fx/W (fy follows with square pixels)."),
    cx: float = typer.Option(0.52, help="Principal point cx/W."),
    cy: float = typer.Option(0.46, help="Principal point cy/H."),
    yaw: float = typer.Option(SynthConfig.yaw_amplitude, help="Amplitude (rad) of the heading oscillation (turns)."),
    pitch: float = typer.Option(SynthConfig.pitch_amplitude, help="Amplitude (rad) of the pitch oscillation."),
    roll: float = typer.Option(
        SynthConfig.roll_amplitude,
        help="Amplitude (rad) of the roll oscillation. Focal lengths are observable only "
        "through rotation: raise these to make learned intrinsics identifiable.",
    ),
    k1: float = typer.Option(
        0.0, help="Radial distortion k1 of the lens (x_d = x_u (1 + k1 r^2 + k2 r^4); barrel below 0, e.g. -0.25)."
    ),
    k2: float = typer.Option(0.0, help="Radial distortion k2 of the lens."),
    bonnet: float = typer.Option(0.0, help="Show the car's bonnet over this share of the height (e.g. 0.15); 0: none."),
    overlay: bool = typer.Option(False, "--overlay", help="Burn a logo and a clock into the top-left corner."),
    name: str = typer.Option(None, help="File stem (default synth_s<seed>_<W>x<H>_<N>)."),
) -> None:
    """Render a synthetic driving sequence (known camera, depth and poses) as H.264 mp4 + npz ground truth."""
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2

    w, h = parse_size(size, multiple=2, minimum=16)  # H.264 with 4:2:0 chroma
    cfg = SynthConfig(
        width=w,
        height=h,
        frames=frames,
        seed=seed,
        fps=fps,
        fx_norm=fx,
        cx_norm=cx,
        cy_norm=cy,
        yaw_amplitude=yaw,
        pitch_amplitude=pitch,
        roll_amplitude=roll,
        k1=k1,
        k2=k2,
        bonnet=bonnet,
        overlay=overlay,
    ).validate()
    file_stem(cfg, name)  # before the bar: a bad name is one line
    p = Progress(
        TextColumn("[bold]synth"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )
    task = p.add_task("synth", total=frames)
    with p:
        mp4, npz = write_synthetic(out, cfg, name, progress=lambda k: p.advance(task, k))
    fxn, fyn, cxn, cyn = cfg.K_norm
    Console().print(
        f"{frames} frames {w}x{h} -> {mp4}\nground truth (depth, poses, K) -> {npz}\n"
        f"camera: fx/W {fxn:.4f}  fy/H {fyn:.4f}  cx/W {cxn:.4f}  cy/H {cyn:.4f}"
        + ("" if k1 == 0 and k2 == 0 else f"  k1 {k1:g}  k2 {k2:g}")
    )
