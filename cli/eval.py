"""`camless eval ...`: the published protocols (KITTI Eigen, improved GT, odometry ATE, intrinsics) and shards with GT."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from camless_cli.console import bar, emit, err, json_option
from camless_wild.errors import ConfigError
from camless_wild.model_card import record_evaluation

group = typer.Typer(
    help="Evaluate a run or checkpoint with the published protocols.",
    epilog="Examples:\n\n  camless eval kitti-eigen runs/camless --kitti /data/kitti_raw --json eigen.json\n\n"
    "  camless eval kitti-odom runs/camless --odom /data/kitti_odometry --seq 09,10\n\n"
    "  camless eval shards runs/camless --data data/synthetic_val --json -",
    no_args_is_help=True,
)


def _finish(
    result: dict, json_path: Optional[Path], tables: list, run: Optional[Path] = None, protocol: str = ""
) -> None:
    emit(result, json_path, tables)
    if run is not None and Path(run).is_dir() and protocol:  # a run folder: its MODEL_CARD.md gets the numbers
        record_evaluation(Path(run), protocol, result)


def _depth(
    run: Path,
    kitti: Path,
    split: str,
    benchmark: bool,
    gt: Optional[Path],
    post_process: bool,
    save_predictions: Optional[Path],
    json_path: Optional[Path],
    skip_missing: bool,
    device: Optional[str],
    predictions: Optional[Path] = None,
    median_scaling: bool = True,
) -> None:
    from camless_wild.eval.protocols import kitti_depth  # lazy: spares importing cv2, h5py, torch
    from camless_wild.eval.report import depth_table  # lazy: spares importing cv2
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = None if predictions is not None else load_model(run, device)
    p, task = bar("eval", None)
    with p:
        res = kitti_depth(
            loaded,
            kitti,
            split,
            benchmark,
            gt,
            post_process,
            save_predictions,
            skip_missing,
            progress=lambda k: p.advance(task, k),
            predictions=predictions,
            median_scaling=median_scaling,
            on_total=lambda n: p.update(task, total=n),
        )
    who = f"{loaded.path.name}, step {loaded.step}" if loaded else f"predictions {predictions}"
    title = f"KITTI {'Eigen improved GT' if benchmark else 'Eigen'} ({res['n_images']} images), {who}"
    protocol = "kitti-eigen-benchmark" if benchmark else "kitti-eigen"
    _finish(res, json_path, [depth_table(title, {"camless": res})], None if predictions is not None else run, protocol)
    if res["n_skipped"]:
        err.print(f"[yellow]{res['n_skipped']} split frames skipped[/] (missing files)")


@group.command(
    "kitti-eigen",
    epilog="Example:\n\n  camless eval kitti-eigen runs/camless --kitti /data/kitti_raw --json eigen.json",
)
def kitti_eigen(
    run: Path = typer.Argument(..., help="Run folder (its latest checkpoint) or a checkpoint file."),
    kitti: Path = typer.Option(..., help="KITTI raw root."),
    gt: Optional[Path] = typer.Option(
        None, help="Ground truth from camless kitti export-gt (default: computed from velodyne)."
    ),
    split_file: Optional[Path] = typer.Option(None, help="Split file (default: the 697 Eigen test frames)."),
    post_process: bool = typer.Option(False, "--post-process", help="monodepth2's flip post-processing."),
    save_predictions: Optional[Path] = typer.Option(None, help="Write the disparities (.npy) here."),
    json_path: Optional[Path] = json_option("the results"),
    skip_missing: bool = typer.Option(
        False, "--skip-missing", help="Evaluate the frames present, report the rest as skipped."
    ),
    device: Optional[str] = typer.Option(None, help="cpu or cuda."),
    predictions: Optional[Path] = typer.Option(
        None, help="Evaluate external disparities (.npy [N,h,w] or a folder) instead; RUN is ignored."
    ),
    median_scaling: bool = typer.Option(
        True, "--median-scaling/--no-median-scaling", help="Per-image median scaling (monocular)."
    ),
) -> None:
    """KITTI Eigen split, velodyne ground truth (depth = velodyne x), Garg crop, per-image median scaling."""
    _depth(
        run,
        kitti,
        str(split_file) if split_file else "eigen",
        False,
        gt,
        post_process,
        save_predictions,
        json_path,
        skip_missing,
        device,
        predictions,
        median_scaling,
    )


@group.command(
    "kitti-eigen-benchmark",
    epilog="Example:\n\n  camless eval kitti-eigen-benchmark runs/camless --kitti /data/kitti_raw",
)
def kitti_eigen_benchmark(
    run: Path = typer.Argument(..., help="Run folder or checkpoint file."),
    kitti: Path = typer.Option(..., help="KITTI raw root with data_depth_annotated/."),
    gt: Optional[Path] = typer.Option(None, help="Ground truth npz (default: read the annotated PNGs)."),
    split_file: Optional[Path] = typer.Option(None, help="Split file (default: the 652 eigen_benchmark frames)."),
    post_process: bool = typer.Option(False, "--post-process"),
    save_predictions: Optional[Path] = typer.Option(None),
    json_path: Optional[Path] = json_option("the results"),
    skip_missing: bool = typer.Option(False, "--skip-missing"),
    device: Optional[str] = typer.Option(None),
) -> None:
    """KITTI Eigen frames with the improved (annotated) ground truth."""
    _depth(
        run,
        kitti,
        str(split_file) if split_file else "eigen_benchmark",
        True,
        gt,
        post_process,
        save_predictions,
        json_path,
        skip_missing,
        device,
    )


def _seqs(text: str) -> list[str]:
    """--seq "09,10" -> ["09", "10"]; ConfigError otherwise (also the options' callback: checked before any work)."""

    try:
        seqs = [f"{int(s):02d}" for s in text.split(",") if s.strip()]
    except ValueError:
        seqs = []
    if not seqs or any(int(s) < 0 for s in seqs):
        raise ConfigError(f"--seq is a comma-separated list of sequence numbers such as 09,10, not '{text}'")
    return seqs


def _check_seqs(value: str) -> str:
    _seqs(value)
    return value


@group.command(
    "kitti-odom", epilog="Example:\n\n  camless eval kitti-odom runs/camless --odom /data/kitti_odometry --seq 09,10"
)
def kitti_odom(
    run: Path = typer.Argument(...),
    odom: Path = typer.Option(..., help="KITTI odometry root (sequences/, poses/)."),
    seq: str = typer.Option("09,10", help="Comma-separated sequences.", callback=_check_seqs),
    json_path: Optional[Path] = json_option("the results"),
    device: Optional[str] = typer.Option(None),
) -> None:
    """Absolute trajectory error over 5-frame windows (mean ± std), as published."""
    from camless_wild.eval.protocols import kitti_odometry  # lazy: spares importing cv2, h5py, torch
    from camless_wild.eval.report import ate_table, intrinsics_table  # lazy: spares importing cv2
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = load_model(run, device)
    p, task = bar("eval odom", None)
    with p:
        res = kitti_odometry(loaded, odom, _seqs(seq), progress=lambda k: p.advance(task, k))
    t = ate_table(f"KITTI odometry ATE (5-frame windows), {loaded.path.name}", res["sequences"], "sequence", pairs=True)
    net = {s: r["intrinsics"] for s, r in res["sequences"].items() if "intrinsics" in r}
    _finish(res, json_path, [t] + ([intrinsics_table("learned intrinsics", net)] if net else []))


@group.command(
    "intrinsics",
    epilog="Examples:\n\n  camless eval intrinsics runs/camless --odom /data/kitti_odometry --seq 09,10\n\n"
    "  camless eval intrinsics runs/camless --video clip.mp4 --reference 0.58,1.92,0.5,0.5",
)
def intrinsics(
    run: Path = typer.Argument(...),
    odom: Optional[Path] = typer.Option(None, help="KITTI odometry root."),
    seq: str = typer.Option("09,10", help="Comma-separated sequences.", callback=_check_seqs),
    video: Optional[Path] = typer.Option(
        None, help="Any video: estimate its camera (normalised to the original frames)."
    ),
    reference: Optional[str] = typer.Option(None, help="fx/W,fy/H,cx/W,cy/H to compare with (for --video)."),
    json_path: Optional[Path] = json_option("the results"),
    device: Optional[str] = typer.Option(None),
) -> None:
    """Per sequence: the self-calibrated K (what --camera video trains on) and, for a --camera net run, the camera net's
    mean ± std over pairs, against calib.txt; or a video's K by the camera net against a reference."""
    from camless_wild.eval.report import intrinsics_table  # lazy: spares importing cv2
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = load_model(run, device)
    if (odom is None) == (video is None):
        raise ConfigError("give either --odom ROOT (with --seq) or --video FILE")
    if video is not None:
        from camless_wild.calibrate import calibrate_video, parse_intrinsics  # lazy: spares importing av, cv2, torch

        ref = parse_intrinsics(reference) if reference else None
        res = calibrate_video(loaded, video, reference=ref)
        _finish(
            res,
            json_path,
            [
                intrinsics_table(
                    f"intrinsics of {video.name} (normalised to the original frames)", {video.name: res["normalized"]}
                )
            ],
        )
        return
    from camless_wild.eval.protocols import kitti_odometry  # lazy: spares importing cv2, h5py, torch

    p, task = bar("eval intrinsics", None)
    with p:
        res = kitti_odometry(loaded, odom, _seqs(seq), progress=lambda k: p.advance(task, k), self_calibration=True)
    seqs = res["sequences"]
    calib = {s: r["self_calibration"]["intrinsics"] for s, r in seqs.items() if r["self_calibration"]["intrinsics"]}
    tables = [intrinsics_table("self-calibrated K (one per sequence) vs calibration", calib)] if calib else []
    for s, r in seqs.items():
        c = r["self_calibration"]
        if c["intrinsics"] is None:
            tables.append(f"sequence {s}: self-calibration {c['status']} ({c['reason']})")
    net = {s: r["intrinsics"] for s, r in seqs.items() if "intrinsics" in r}
    if net:
        tables.append(intrinsics_table("the camera net's K (mean ± std over pairs) vs calibration", net))
    _finish(
        {
            "sequences": {s: {k: r[k] for k in ("intrinsics", "self_calibration") if k in r} for s, r in seqs.items()},
            "checkpoint": res["checkpoint"],
            "config": res["config"],
        },
        json_path,
        tables,
    )


@group.command("shards", epilog="Example:\n\n  camless eval shards runs/camless --data data/synthetic_val")
def shards(
    run: Path = typer.Argument(...),
    data: list[str] = typer.Option(
        ..., help="Dataset folder(s) (or name=PATH) whose shards carry ground truth (synthetic)."
    ),
    json_path: Optional[Path] = json_option("the results"),
    device: Optional[str] = typer.Option(None),
) -> None:
    """Depth metrics, ATE and intrinsics error against the ground truth stored in shards (the synthetic world)."""
    from camless_wild.eval.protocols import shards as run_shards  # lazy: spares importing cv2, h5py, torch
    from camless_wild.eval.report import ate_table, depth_table, intrinsics_table, shards_json  # lazy: cv2
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = load_model(run, device)
    p, task = bar("eval shards", None)
    with p:
        res = run_shards(loaded, list(data), progress=lambda k: p.advance(task, k))
    tables = [
        depth_table(f"depth on shards with ground truth, {loaded.path.name}", res["datasets"]),
        ate_table("ATE (5-frame windows)", res["datasets"]),
    ]
    ints = {n: r["intrinsics"] for n, r in res["datasets"].items() if "intrinsics" in r}
    if ints:
        tables.append(intrinsics_table("learned intrinsics vs truth", ints))
    _finish(shards_json(res), json_path, tables, run, "shards")
