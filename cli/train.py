"""`camless train`: the intrinsics-free trainer on mixed shard datasets."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from camless_cli.choices import (
    CameraMode,
    CameraModel,
    Encoder,
    Kernels,
    LearnedOrGiven,
    Lens,
    PoseReading,
    PrincipalPoint,
    Upsample,
)
from camless_cli.console import check_out_folder
from camless_wild.config import default_of
from camless_wild.errors import ConfigError
from camless_wild.run_folder import latest, resolve_config

commands = typer.Typer()  # registered by camless_cli.app

EXAMPLE = """
Examples:

  camless train --mix kitti,wild --data data --out runs/camless

  camless train --data data --mix kitti:0.7,wild:0.3 --out runs/mix --epochs 25

  camless train --data data --mix wild --size 192x64 --batch-size 2 --encoder resnet18 --pose-encoder resnet18 --pretrained none --steps 100 --out runs/smoke

  torchrun --nproc_per_node 4 -m camless_cli train --data data --mix kitti,wild --out runs/ddp
"""


def _h(text: str, name: str) -> str:
    """Help with the default the run will use when neither the flag nor --config / --resume sets it."""

    return f"{text} (default {default_of(name)}, unless --config or --resume sets it)"  # no [...]: rich markup


def _focal(value: Optional[str]) -> Optional[float]:

    if value is None:
        return None
    try:
        f = float(value)
    except ValueError:
        f = float("nan")
    if not 0 < f < 100:
        raise ConfigError(f"--focal is f/W, the focal length over the image width (e.g. 0.9), not '{value}'")
    return f


@commands.command(epilog=EXAMPLE)
def train(
    out: Path = typer.Option(
        ..., "--out", "-o", help="Run folder: config.json, checkpoints/, metrics.jsonl, tb/.", callback=check_out_folder
    ),
    data: Optional[list[str]] = typer.Option(
        None,
        help="DIR with one sub-folder per dataset, or name=PATH (repeatable); config.json stores it absolute, so the "
        "run resumes, serves as --config and evaluates from any folder.",
    ),
    mix: Optional[str] = typer.Option(None, help="kitti,wild (by size) or kitti:0.7,wild:0.3 (probabilities)."),
    config: Optional[Path] = typer.Option(
        None,
        help="Start from this config.json; flags override it. A relative data path in it is taken from the file's "
        "folder where it exists there, else from the working directory.",
    ),
    epochs: Optional[int] = typer.Option(None, help=_h("Epochs.", "epochs")),
    steps: Optional[int] = typer.Option(None, help="Stop after this many optimizer steps in total (smoke runs)."),
    size: Optional[str] = typer.Option(None, help=_h("Training size WxH.", "size")),
    batch_size: Optional[int] = typer.Option(None, help=_h("Batch size per process.", "batch_size")),
    encoder: Optional[Encoder] = typer.Option(None, help=_h("Depth encoder.", "encoder")),
    pose_encoder: Optional[Encoder] = typer.Option(None, help=_h("Pose encoder.", "pose_encoder")),
    pretrained: Optional[str] = typer.Option(
        None, help=_h("none | imagenet | PATH to a torchvision state dict.", "pretrained")
    ),
    upsample: Optional[Upsample] = typer.Option(
        None, help=_h("espcn (paper) or nearest (monodepth2 ablation).", "upsample")
    ),
    uncertainty: Optional[bool] = typer.Option(
        None, "--uncertainty/--no-uncertainty", help=_h("Uncertainty head and loss (eq. 3).", "uncertainty")
    ),
    automask: Optional[bool] = typer.Option(
        None,
        "--automask/--no-automask",
        help=_h("monodepth2's auto-masking: pixels the unwarped source explains better are left out.", "automask"),
    ),
    camera: Optional[CameraMode] = typer.Option(
        None,
        help=_h(
            "Where K comes from: video (each video's self-calibration from ingest; undetermined videos get the "
            "median f/W of the determined ones), net (the paper's camera net), given (the data's calibration).",
            "camera",
        ),
    ),
    focal: Optional[str] = typer.Option(
        None,
        callback=_focal,
        help="With --camera video: this f/W (focal length over image width, e.g. 0.9) for every video.",
    ),
    camera_model: Optional[CameraModel] = typer.Option(
        None,
        help=_h(
            "--camera net: square (one focal length in pixels) or free (fx, fy separate, the paper).", "camera_model"
        ),
    ),
    principal_point: Optional[PrincipalPoint] = typer.Option(
        None, help=_h("centre (fixed at the image centre) or learned (the paper).", "principal_point")
    ),
    lens: Optional[Lens] = typer.Option(
        None,
        help=_h(
            "video (a video whose lens bends is trained on its frames undistorted with its camera's k1) or pinhole "
            "(every frame as stored, k1 ignored).",
            "lens",
        ),
    ),
    pose_reading: Optional[PoseReading] = typer.Option(
        None,
        help=_h(
            "plain (the paper) or focal (pitch, yaw and lateral translation in units of the learned focal length).",
            "pose_reading",
        ),
    ),
    pose: Optional[LearnedOrGiven] = typer.Option(
        None, help=_h("learned, or given (true poses of synthetic shards; for debugging data).", "pose")
    ),
    depth: Optional[LearnedOrGiven] = typer.Option(
        None, help=_h("learned, or given (true depth of synthetic shards; for debugging K).", "depth")
    ),
    lr: Optional[float] = typer.Option(None, help=_h("Learning rate (x0.1 after 15 epochs).", "lr")),
    camera_lr: Optional[float] = typer.Option(
        None, help="--camera net: learning rate of the camera heads' biases (default: --lr)."
    ),
    camera_warmup: Optional[int] = typer.Option(
        None,
        help=_h("--camera net: steps during which K stays at its init (0: the paper).", "camera_warmup"),
    ),
    refine_focal: Optional[bool] = typer.Option(
        None,
        "--refine-focal/--no-refine-focal",
        help=_h(
            "--camera video: learn one scale of each video's focal length from the photometric loss (to measure; "
            "BENCHMARKS.md).",
            "refine_focal",
        ),
    ),
    refine_focal_lr: Optional[float] = typer.Option(
        None, help=_h("--refine-focal: learning rate of the per-video log-scales.", "refine_focal_lr")
    ),
    refine_focal_warmup: Optional[int] = typer.Option(
        None, help=_h("--refine-focal: steps before the focal lengths start to move.", "refine_focal_warmup")
    ),
    seed: Optional[int] = typer.Option(None, help=_h("Seed of initialisation, data order and augmentation.", "seed")),
    workers: Optional[int] = typer.Option(None, help=_h("DataLoader worker processes.", "workers")),
    amp: Optional[bool] = typer.Option(
        None, "--amp/--no-amp", help=_h("Mixed precision (bf16, or fp16 with loss scaling).", "amp")
    ),
    val_data: Optional[list[str]] = typer.Option(
        None,
        "--val",
        help="Validation data with ground truth (name=PATH or DIR), evaluated each epoch (or each --val-every steps).",
    ),
    val_every: Optional[int] = typer.Option(None, help="Validate every N steps instead of at each epoch end."),
    save_every: Optional[int] = typer.Option(
        None, help=_h("Checkpoint every N steps (and at every epoch end).", "save_every")
    ),
    log_every: Optional[int] = typer.Option(None, help=_h("Log every N steps.", "log_every")),
    epoch_length: Optional[int] = typer.Option(None, help="Samples per epoch (default: the mixed datasets' size)."),
    kernels: Optional[Kernels] = typer.Option(
        None,
        help=_h(
            "fast (the optimised loss kernels, dense decoder gradient, fused Adam, small convolutions as matrix "
            "products) or reference (the plain formulas and oneDNN's convolutions they are tested against).",
            "kernels",
        ),
    ),
    deterministic: Optional[bool] = typer.Option(
        None, "--deterministic/--nondeterministic", help="Deterministic kernels."
    ),
    device: Optional[str] = typer.Option(None, help="cpu, cuda, cuda:N or mps (default: cuda when available)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
) -> None:
    """Train depth, pose and uncertainty from shards, each video with its own self-calibrated camera (the paper's recipe
    otherwise; --camera net is the paper's camera net)."""
    flags = dict(locals())  # every option by its name: a new option is one parameter here and one field in TrainConfig
    from camless_wild.train import distributed  # lazy: spares importing torch
    from camless_wild.train.trainer import Trainer  # lazy: spares importing cv2, h5py, torch

    cfg = resolve_config(out, resume, config, flags)
    console = Console(stderr=True)
    if resume and latest(out) is None:
        console.print(f"--resume: {out} holds no checkpoint yet; a new run starts there", highlight=False)
    progress = Progress(
        TextColumn("[bold]train"),
        TextColumn("epoch {task.fields[epoch]}"),
        BarColumn(),
        TextColumn("step {task.completed}/{task.total}"),
        TextColumn("{task.fields[ips]:.1f} img/s"),
        TextColumn("loss {task.fields[loss]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
    )
    task = progress.add_task("train", total=1, epoch=0, ips=0.0, loss="-")
    state = {"t": time.time(), "n": 0}

    def on_event(kind: str, d: dict) -> None:
        if kind == "start":
            progress.update(task, total=d["total"], completed=d["step"])
            if d["step"]:
                console.print(f"resuming at step {d['step']} of {d['total']}")
        elif kind == "step":
            state["n"] += cfg.batch_size
            ips = state["n"] / max(1e-9, time.time() - state["t"])
            progress.update(
                task,
                completed=d["step"],
                epoch=d["epoch"],
                ips=ips,
                loss="-" if d["loss"] is None else f"{d['loss']:.4f}",
            )
        elif kind == "cameras":
            console.print(camera_line(d), soft_wrap=True)
        elif kind == "val":
            console.print(
                f"validation at step {d['step']}: abs_rel {d.get('val/abs_rel', float('nan')):.4f}  "
                f"delta1 {d.get('val/delta1', float('nan')):.3f}"
            )

    trainer = Trainer(cfg, out, resume=resume, device=device, on_event=on_event)
    if not trainer.info.main:
        progress.disable = True
    try:
        with progress:
            result = trainer.fit()
    finally:
        distributed.cleanup()  # a torchrun run ends its process group here
    if not trainer.info.main:
        return
    last = result["last"]
    t = Table(title=f"camless train: {out}")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_row("steps", f"{result['step']} / {result['total_steps']}")
    if last:
        what = "learned" if cfg.model.camera == "net" else "last batch's"
        t.add_row("loss", f"{last['loss']:.4f}")
        t.add_row(f"{what} fx/W  fy/H", f"{last['fx']:.4f}  {last['fy']:.4f}")
        t.add_row(f"{what} cx/W  cy/H", f"{last['cx']:.4f}  {last['cy']:.4f}")
    t.add_row("non-finite steps skipped", str(result["nonfinite_skipped"]))
    Console().print(t)
    if result["interrupted"]:
        console.print(
            f"[yellow]interrupted[/]: checkpoint saved at step {result['step']}; rerun with --resume to continue"
        )
        raise typer.Exit(130)


def camera_line(d: dict) -> str:
    """One line on the run's cameras (video_cameras.RunCameras.summary)."""
    if d["mode"] == "given":
        return f"cameras: the data's calibration for {d['videos']} video(s)"
    if d.get("focal") is not None:
        return f"cameras: f/W {d['focal']:.4f} (--focal) for {d['videos']} video(s)"
    line = f"cameras: {d['self_calibrated']} of {d['videos']} video(s) self-calibrated"
    if d["on_pooled_focal"]:
        line += (
            f"; {len(d['on_pooled_focal'])} undetermined on the pooled f/W {d['pooled_f_norm']:.4f} "
            f"(median of {len(d['pooled_from'])}): {', '.join(d['on_pooled_focal'])}"
        )
    return line
