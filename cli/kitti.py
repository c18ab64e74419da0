"""`camless kitti prepare` and `camless kitti export-gt`."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from camless_cli.choices import GroundTruth, OnOff, Resize
from camless_cli.console import bar, check_out_file, check_out_folder
from camless_cli.console import out as stdout

group = typer.Typer(
    epilog="Examples:\n\n  camless kitti prepare /data/kitti_raw --split eigen_zhou --out data/kitti\n\n"
    "  camless kitti export-gt /data/kitti_raw --split eigen --out gt_eigen.npz",
    help="KITTI raw: shards without intrinsics for training, ground truth for evaluation.",
    no_args_is_help=True,
)


@group.command(epilog="Example:\n\n  camless kitti prepare /data/kitti_raw --split eigen_zhou --out data/kitti")
def prepare(
    root: Path = typer.Argument(..., help="KITTI raw root (holds 2011_09_26/ ...)."),
    split: str = typer.Option(
        "eigen_zhou", help="Split name (eigen_zhou, eigen_zhou_val, eigen, ...) or a split file."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder for the shards.", callback=check_out_folder),
    resize: Resize = typer.Option(
        Resize.crop, help="crop: width 640 keeping aspect + centre crop (in-the-wild); direct: stretch (monodepth2)."
    ),
    size: str = typer.Option("640x192", help="Stored frame size WxH."),
    workers: int = typer.Option(1, min=1, help="Parallel processes (one drive each)."),
    force: bool = typer.Option(False, "--force", help="Rewrite shards that already exist."),
    calibrate: OnOff = typer.Option(
        OnOff.on, help="Self-calibrate each drive's camera from its stored frames, as for any video (off skips it)."
    ),
) -> None:
    """Shards per drive and camera from a split: each target with its -1/+1 neighbours; KITTI's intrinsics only as
    metadata (evaluation, --camera given); each drive's own camera self-calibrated from its frames."""
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2
    from camless_wild.data.kitti.prepare import prepare as run  # lazy: spares importing cv2, h5py, torch

    w, h = parse_size(size)
    progress, task = bar("kitti prepare", None)
    with progress:
        rows, stats = run(
            root,
            split,
            out,
            resize.value,
            (w, h),
            workers,
            force,
            on_jobs=lambda n: progress.update(task, total=n),
            on_done=lambda r: progress.advance(task),
            calibrate=calibrate is OnOff.on,
        )
    t = Table(title=f"kitti prepare: {split} -> {out}")
    for c in ("drive", "targets", "skipped (no neighbours)", "frames stored", "camera (f/W)", "shard"):
        t.add_column(c)
    for r in rows:
        cam = r.calib_status + (f" {r.f_norm:.4f}" if r.f_norm is not None else "") if r.calib_status else "-"
        t.add_row(r.source, str(r.n_targets), str(r.n_skipped), str(r.n_frames), cam, r.shard or "-")
    stdout().print(t)
    stdout().print(
        f"{stats['n_frames']} frames in {stats['by_status']['ok']} shards; {stats['n_skipped_targets']} of "
        f"{stats['n_targets']} targets skipped for lack of neighbours"
    )


@group.command(
    "export-gt",
    epilog="Examples:\n\n  camless kitti export-gt /data/kitti_raw --split eigen --out gt_eigen.npz\n\n"
    "  camless kitti export-gt /data/kitti_raw --split eigen_benchmark --out gt_benchmark.npz",
)
def export_gt(
    root: Path = typer.Argument(..., help="KITTI raw root (with data_depth_annotated/ for eigen_benchmark)."),
    split: str = typer.Option("eigen", help="eigen, eigen_benchmark or a split file."),
    out: Path = typer.Option(..., "--out", "-o", help="Output .npz.", callback=check_out_file),
    source: GroundTruth = typer.Option(
        GroundTruth.auto, help="velodyne (Eigen protocol), annotated (improved GT) or auto (by split)."
    ),
    skip_missing: bool = typer.Option(
        False, "--skip-missing", help="Leave out frames without ground truth instead of failing."
    ),
) -> None:
    """Ground-truth depth maps at the original image size, one per split line, as an npz."""
    from camless_wild.data.kitti.groundtruth import export_gt as run  # lazy: spares importing cv2

    progress, task = bar("export-gt", None)
    with progress:
        res = run(
            root,
            split,
            out,
            source.value,
            skip_missing,
            progress=lambda k: progress.advance(task, k),
            on_total=lambda n: progress.update(task, total=n),
        )
    stdout().print(
        f"{res['n_images']} ground-truth depth maps ({res['source']}) -> {res['out']}"
        + (f"; {res['n_skipped']} skipped (no ground truth)" if res["n_skipped"] else "")
    )
