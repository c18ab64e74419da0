"""`camless calibrate`: the camera of a video nobody calibrated."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from camless_cli.console import emit, err, escape, json_option, positive_finite
from camless_wild import run_folder
from camless_wild.errors import DataError
from camless_wild.run_folder import CHECKPOINTS, CONFIG

commands = typer.Typer()  # registered by camless_cli.app

EXAMPLE = """
Examples:

  camless calibrate dashcam.mp4                    # self-calibration of the video (structure from motion)

  camless calibrate data/wild                      # the shards of a dataset folder that have no camera yet

  camless calibrate runs/camless                   # the videos a run trained on and their cameras

  camless calibrate runs/camless dashcam.mp4       # the run's K for the video (its camera net's, for --camera net)
"""


def _is_run(p: Path) -> bool:

    return p.suffix == ".pt" or (p / CONFIG).is_file() or (p / CHECKPOINTS).is_dir()


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


@commands.command(epilog=EXAMPLE)
def calibrate(
    target: Path = typer.Argument(..., help="A video file, a dataset folder (ingest, kitti prepare) or a run folder."),
    video: Optional[Path] = typer.Argument(
        None,
        help="With a run: a video; the K the run trained it on, else its self-calibration (the camera net's, for a "
        "--camera net run).",
    ),
    fps: float = typer.Option(10.0, help="Sampling rate of the frames.", callback=positive_finite),
    size: str = typer.Option("640x192", help="Self-calibration: the frame size ingest stores (resize, centre crop)."),
    force: bool = typer.Option(False, "--force", help="Dataset folder: calibrate every shard again."),
    json_path: Optional[Path] = json_option("the result"),
    device: Optional[str] = typer.Option(None, help="With a run: the device of its networks."),
) -> None:
    """The camera of a video: its self-calibration from its own frames (structure from motion on the windows that turn,
    status determined or undetermined), or with a run, the run's camera net (mean ± std over frame pairs); fx, fy, cx, cy
    in pixels of the original video."""

    if not target.exists():
        raise DataError(f"{target} does not exist; give a video file, a dataset folder or a run folder")
    if video is not None and not _is_run(target):
        raise DataError(
            f"camless calibrate RUN VIDEO: {target} is not a run (a folder with config.json or checkpoints/, or a .pt "
            f"file); for a video alone: camless calibrate VIDEO"
        )
    if video is not None or _is_run(target):
        cams = run_folder.load_cameras(target) if target.is_dir() else None
        if cams is not None and video is None:
            _run_cameras(target, cams, json_path)
        elif cams is not None:
            cam = cams.find(video.name)
            if cam is None:  # a video the run did not train on: its own self-calibration
                _video(video, size, fps, json_path, source="self-calibration")
            else:
                _stored(target, cam, video, json_path)
        elif video is None:
            _net_run_cameras(target, json_path, device)
        else:
            _camera_net(target, video, fps, json_path, device)
    elif target.is_dir():
        _dataset(target, force, json_path)
    else:
        _video(target, size, fps, json_path)


def _run_cameras(run: Path, cams, json_path: Optional[Path]) -> None:
    t = Table(title=f"cameras of the {len(cams.videos)} video(s) {run} trained on (--camera {cams.mode})")
    for c in ("dataset", "video", "f/W", "fy/H", "cx/W", "cy/H", "k1", "found by", "status", "windows"):
        t.add_column(c)
    for v in cams.videos:
        t.add_row(
            v.dataset,
            v.video,
            *[f"{x:.4f}" for x in v.K_norm],
            f"{v.k1:+.3f}",
            v.found_by + (f", refined x{v.refined_scale:.4f}" if v.refined_scale is not None else ""),
            v.status + (f" ({v.reason})" if v.reason else ""),
            v.windows,
        )
    extra = []
    if cams.pooled_from:
        extra.append(f"pooled f/W {cams.pooled_f_norm:.4f}: the median of {len(cams.pooled_from)} determined video(s)")
    emit({"run": str(run), "source": "run", **cams.to_dict()}, json_path, [t, *extra])


def _stored(run: Path, cam, video: Path, json_path: Optional[Path]) -> None:
    from camless_wild.calibrate import run_camera_of_video  # lazy: spares importing av, cv2, torch

    res = run_camera_of_video(cam, video)
    t = Table(title=f"camera of {video.name} in {run}: {cam.found_by}" + (f", {cam.status}" if cam.status else ""))
    for c in ("", "f/W", "fx", "fy", "cx", "cy", "k1", "windows agreeing"):
        t.add_column(c, justify="right" if c else "left")
    t.add_row(
        f"stored ({cam.size[0]}x{cam.size[1]} frames; pixels of the video)",
        f"{res['f_norm']:.4f}",
        *[f"{res[k]:.1f}" for k in ("fx", "fy", "cx", "cy")],
        f"{res['k1']:+.3f}",
        cam.windows,
    )
    emit(res, json_path, [t])


def _video(video: Path, size: str, fps: float, json_path: Optional[Path], source: str = "self-calibration") -> None:
    from camless_wild.calibrate import self_calibrate_video  # lazy: spares importing av, cv2, torch
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2

    w, h = parse_size(size)
    with err.status(f"self-calibrating {escape(video.name)} (structure from motion on the windows that turn)"):
        res = {"source": source, **self_calibrate_video(video, (w, h), fps)}
    t = Table(title=f"camera of {video.name}: {res['status']}" + (f" ({res['reason']})" if res["reason"] else ""))
    for c in ("", "f/W", "± spread", "fx", "fy", "cx", "cy", "k1", "windows agreeing", "s"):
        t.add_column(c, justify="right" if c else "left")
    determined = res["f_norm"] is not None
    t.add_row(
        f"self-calibration ({w}x{h} frames)" + (f", by the {res['decided_by']}" if determined else ""),
        _fmt(res["f_norm"], ".4f"),
        _fmt(res["f_norm_spread"], ".4f"),
        *[_fmt(res[k], ".1f") for k in ("fx", "fy", "cx", "cy")],
        f"{res['k1']:+.3f} ({res['lens']})" if determined else "-",
        f"{res['n_agreeing']} of {res['n_windows']}",
        f"{res['seconds']:.1f}",
    )
    for x in res["windows"]:
        t.add_row(
            f"  window frames {x['frames'][0]}-{x['frames'][1]}",
            _fmt(x["f_norm"], ".4f"),
            f"turns {x['rotation_deg']:.1f}°",
            f"{x['registered_fraction']:.0%} registered",
            "",
            "",
            "",
            _fmt(x.get("k1"), "+.3f"),
            "agrees" if x["agrees"] else ("counts" if x["counts"] else "-"),
            f"{x['seconds']:.1f}",
        )
    for x in res.get("long") or []:
        fit = x["fit"] or {}
        t.add_row(
            f"  reconstruction of {x.get('of', 'the longest segment')} from {x['f_norm_start']} W",
            _fmt(fit.get("f_norm"), ".4f"),
            f"turns {x['rotation_deg']:.1f}°",
            f"{x['registered_fraction']:.0%} registered",
            "-" if fit.get("sigma_f") is None else f"sigma {fit['sigma_f']:.1%}",
            "",
            "",
            _fmt(fit.get("k1"), "+.3f"),
            "counts" if x["counts"] else x["why_not"],
            f"{x['seconds']:.1f}",
        )
    pp = (
        ""
        if not determined
        else f"principal point {res['principal_point_from']} (cx {res['cx']:.1f}, cy {res['cy']:.1f})"
    )
    emit(res, json_path, [t, pp] if pp else [t])


def _dataset(folder: Path, force: bool, json_path: Optional[Path]) -> None:

    from camless_wild.data.camera_stage import calibrate_dataset  # lazy: spares importing cv2, h5py

    def on_done(row) -> None:
        err.print(f"{escape(row.source)}: {row.calib_status} f/W {_fmt(row.f_norm, '.4f')} ({row.calib_seconds:.0f} s)")

    rows = calibrate_dataset(folder, force, os.cpu_count() or 1, on_done)
    t = Table(title=f"cameras calibrated in {folder}: {len(rows)}")
    for c in ("source", "status", "f/W", "spread", "windows", "s"):
        t.add_column(c)
    for r in rows:
        t.add_row(
            r.source,
            r.calib_status,
            _fmt(r.f_norm, ".4f"),
            _fmt(r.f_norm_spread, ".4f"),
            r.calib_windows,
            f"{r.calib_seconds:.1f}",
        )
    emit({"folder": str(folder), "calibrated": [r.__dict__ for r in rows]}, json_path, [t])


def _check_net(loaded, run: Path) -> None:
    """A run without cameras.json must be a --camera net run: its camera net is what it learned K with."""

    mode = loaded.config.model.camera
    if mode != "net":
        raise DataError(
            f"{run} trained with --camera {mode} but its cameras.json is missing (a checkpoint outside its run "
            f"folder, or the file was removed): give the run folder, or self-calibrate the video: camless calibrate VIDEO"
        )


def _net_run_cameras(run: Path, json_path: Optional[Path], device: Optional[str]) -> None:
    from camless_wild.calibrate import net_cameras_of_run  # lazy: spares importing av, cv2, torch
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = load_model(run, device)
    _check_net(loaded, run)
    with err.status(f"the camera net of {escape(str(run))} on the videos it trained on"):
        videos = net_cameras_of_run(loaded)
    t = Table(title=f"cameras of the {len(videos)} video(s) {run} trained on (--camera net: mean ± std over pairs)")
    for c in ("dataset", "video", "fx/W", "fy/H", "cx/W", "cy/H", "pairs"):
        t.add_column(c)
    for v in videos:
        k = [f"{v[n]['mean']:.4f} ± {v[n]['std']:.4f}" for n in ("fx", "fy", "cx", "cy")]
        t.add_row(v["dataset"], v["video"], *k, str(v["n_pairs"]))
    emit({"run": str(run), "source": "net", "mode": "net", "videos": videos}, json_path, [t])


def _camera_net(run: Path, video: Path, fps: float, json_path: Optional[Path], device: Optional[str]) -> None:
    from camless_wild.calibrate import calibrate_video  # lazy: spares importing av, cv2, torch
    from camless_wild.inference import load_model  # lazy: spares importing cv2, torch

    loaded = load_model(run, device)
    _check_net(loaded, run)
    res = {"source": "net", **calibrate_video(loaded, video, fps)}
    w0, h0 = res["source_size"]
    t = Table(title=f"camera of {video.name} ({w0}x{h0}) by the camera net of {run}, {res['n_pairs']} frame pairs")
    for c in ("", "fx", "fy", "cx", "cy"):
        t.add_column(c, justify="right" if c else "left")
    t.add_row(
        "pixels", *[f"{res['pixels'][k]['mean']:.1f} ± {res['pixels'][k]['std']:.1f}" for k in ("fx", "fy", "cx", "cy")]
    )
    t.add_row(
        "normalised",
        *[f"{res['normalized'][k]['mean']:.4f} ± {res['normalized'][k]['std']:.4f}" for k in ("fx", "fy", "cx", "cy")],
    )
    emit(res, json_path, [t])
