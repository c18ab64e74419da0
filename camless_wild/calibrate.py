"""The camera of a video nobody calibrated: its self-calibration (selfcalib.py, on the frames ingest would store), or a
run's camera net's K over frame pairs; both mapped back to the pixels of the original video."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from camless_wild.camera.selfcalib import undetermined
from camless_wild.camera.sfm import load_pycolmap
from camless_wild.camera.video_cameras import camera_K
from camless_wild.data.frames import crop_to_source, plan_cover_crop
from camless_wild.data.sources import expand_sources
from camless_wild.data.video import DecodeStats, iter_subsampled, probe
from camless_wild.errors import ConfigError, DataError, SourceError
from camless_wild.inference import describe, intrinsics_summary, predict_pairs

if TYPE_CHECKING:
    from camless_wild.inference import LoadedModel


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """'fx/W,fy/H,cx/W,cy/H' -> four floats; ConfigError otherwise."""

    try:
        ref = tuple(float(v) for v in text.split(","))
    except ValueError:
        ref = ()
    if len(ref) != 4:
        raise ConfigError(f"--reference must be four numbers fx/W,fy/H,cx/W,cy/H, not '{text}'")
    return ref  # type: ignore[return-value]


def calibrate_video(
    loaded: LoadedModel,
    video: Path,
    fps: float | None = None,
    max_pairs: int = 2000,
    reference: tuple[float, float, float, float] | None = None,
) -> dict:
    """Frames resized to cover the train size and centre-cropped (any aspect), K per consecutive pair, back to the original."""

    video = Path(video)
    if not video.is_file():
        raise DataError(f"video {video} does not exist")
    w, h = loaded.size
    try:
        info = probe(video)
    except SourceError as e:
        raise DataError(str(e)) from None
    plan = plan_cover_crop(info.width, info.height, w, h)
    stats = DecodeStats()
    rate = fps or 10.0
    frames = []
    for _, _, bgr in iter_subsampled(video, rate, plan, stats, info.rotation):
        frames.append(bgr[..., ::-1].copy())
        if len(frames) > max_pairs:
            break
    if len(frames) < 2:
        raise DataError(f"{video.name} gives fewer than 2 frames at {rate:g} fps; nothing to calibrate")
    _, k_crop = predict_pairs(loaded, frames)
    k_src = crop_to_source(k_crop, (info.width, info.height), plan.scale, plan.crop)
    norm = intrinsics_summary(k_src, reference)
    pix = {}
    for j, (name, size) in enumerate(
        (("fx", info.width), ("fy", info.height), ("cx", info.width), ("cy", info.height))
    ):
        pix[name] = {"mean": float(k_src[:, j].mean() * size), "std": float(k_src[:, j].std() * size)}
    out = {
        "video": str(video),
        "source_size": [info.width, info.height],
        "crop": list(plan.crop),
        "resize_scale": list(plan.scale),
        "n_pairs": int(len(k_src)),
        "fps": rate,
        "normalized": norm,
        "pixels": pix,
        "crop_normalized": intrinsics_summary(k_crop, None),
        **describe(loaded),
    }
    return out


def net_cameras_of_run(loaded: LoadedModel, max_pairs: int = 100) -> list[dict]:
    """A --camera net run's videos (the shards of its config's --data) and the camera net's K on each: mean and std of
    (fx/W, fy/H, cx/W, cy/H) over up to max_pairs consecutive pairs of its stored frames. DataError when the run's data
    is gone (then `camless calibrate RUN VIDEO` still answers for a video file)."""
    from camless_wild.data.datasets import open_dataset, resolve_data  # lazy: spares importing h5py
    from camless_wild.data.shards import ShardReader  # lazy: spares importing h5py

    try:
        datasets = [open_dataset(name, root) for name, root in resolve_data(loaded.config.data).items()]
    except DataError as e:
        raise DataError(
            f"the run's training data cannot be read ({e}); give a video: camless calibrate RUN VIDEO"
        ) from None
    out = []
    for ds in datasets:
        for shard in ds.shards:
            with ShardReader(shard.path) as r:
                seg = r.array("segment")
                ks = []
                for s in np.unique(seg):
                    idx = np.nonzero(seg == s)[0][: max_pairs - sum(len(k) for k in ks) + 1]
                    if len(idx) >= 2:
                        ks.append(predict_pairs(loaded, [r.frame(int(i)) for i in idx])[1])
            if ks:
                k = intrinsics_summary(np.concatenate(ks), shard.metadata_K)
                out.append({"dataset": ds.name, "video": shard.path.stem, "source_video": shard.source, **k})
    return out


def self_calibrate_video(video: Path, size: tuple[int, int] = (640, 192), fps: float = 10.0, threads: int = 0) -> dict:
    """The self-calibration of a video file, exactly as `camless ingest` makes it: decoded at fps, resized and cropped to
    size, static frames dropped, into a temporary shard whose frames selfcalib reads (without the synthetic world's ground
    truth, which the camera does not read). The camera's fields (status,
    reason, f_norm of the stored frames, f_norm_spread, windows, seconds, lens, k1, principal point) and fx, fy, cx, cy
    in pixels of the original video (None when undetermined; k1 is the same in the original's normalised coordinates); a video ingest refuses is `undetermined` with the reason, a file that is not a video
    at all a DataError."""

    from camless_wild.data.camera_stage import calibrate_shard  # lazy: spares importing h5py
    from camless_wild.data.ingest import IngestOptions, make_shard  # lazy: spares importing h5py
    from camless_wild.data.shards import read_attrs  # lazy: spares importing h5py

    video = Path(video)
    if not video.is_file():
        raise DataError(f"video {video} does not exist")
    try:
        probe(video)  # a file that is no video at all is an error; a video ingest refuses (portrait...) is undetermined
    except SourceError as e:
        raise DataError(str(e)) from None
    load_pycolmap()
    t0 = time.time()
    (src,) = expand_sources([str(video)])
    with tempfile.TemporaryDirectory(prefix="camless-calibrate-") as tmp:
        row = make_shard(src, tmp, IngestOptions(fps=fps, width=size[0], height=size[1], ground_truth=False))
        if row.status != "ok":
            too_few = row.status in ("too_short", "too_static")
            cam = undetermined(f"{'too few frames' if too_few else 'unusable video'}: {row.error}", size).as_dict()
            attrs = None
        else:
            path = Path(tmp) / row.shard
            cam = calibrate_shard(path, threads or os.cpu_count() or 1)
            attrs = read_attrs(path)
    out = {"video": str(video), **cam, "seconds": time.time() - t0, "calibration_seconds": cam["seconds"]}
    out["fx"] = out["fy"] = out["cx"] = out["cy"] = None
    if attrs is not None:
        w0, h0 = attrs["source_size"]
        x0, y0, w, h = attrs["crop"]
        out.update(source_size=[w0, h0], crop=[x0, y0, w, h], frames=int(attrs["n_frames"]))
        out.update(damaged_packets=int(attrs.get("decode_errors", 0)), segments=int(attrs.get("n_segments", 0)))
        if cam["f_norm"] is not None:
            k = np.array([camera_K(cam, (w, h))])
            scale = (attrs["resized_size"][0] / w0, attrs["resized_size"][1] / h0)
            src = crop_to_source(k, (w0, h0), scale, (x0, y0, w, h))[0]
            out.update(fx=float(src[0] * w0), fy=float(src[1] * h0), cx=float(src[2] * w0), cy=float(src[3] * h0))
    return out


def run_camera_of_video(cam, video: Path) -> dict:
    """The K a --camera video | given run trained a video on (video_cameras.VideoK), in the fields of
    self_calibrate_video, with fx, fy, cx, cy mapped to the pixels of the video file (ingest's resize and centre crop)."""

    try:
        info = probe(Path(video))
    except SourceError as e:
        raise DataError(str(e)) from None
    w, h = cam.size
    plan = plan_cover_crop(info.width, info.height, w, h)
    src = crop_to_source(np.array([cam.K_norm]), (info.width, info.height), plan.scale, plan.crop)[0]
    return {
        "video": str(video),
        "source": "run",
        "found_by": cam.found_by,
        "status": cam.status or cam.found_by,
        "reason": cam.reason,
        "f_norm": cam.f_norm,
        "f_norm_calibrated": cam.f_norm_calibrated,
        "f_norm_spread": cam.f_norm_spread,
        "windows": cam.calib_windows,
        "windows_agreeing": cam.windows,
        "k1": cam.k1,
        "seconds": cam.calib_seconds,
        "K_norm": list(cam.K_norm),
        "size": list(cam.size),
        "source_size": [info.width, info.height],
        "fx": float(src[0] * info.width),
        "fy": float(src[1] * info.height),
        "cx": float(src[2] * info.width),
        "cy": float(src[3] * info.height),
    }
