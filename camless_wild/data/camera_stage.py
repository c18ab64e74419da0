"""The camera stage of ingest and kitti prepare: a committed shard's stored frames -> its video's self-calibrated camera
(selfcalib.py), written into the shard (shards.write_camera) and onto its manifest row.

It runs after the shard is committed, so a kill during calibration costs only the calibration: the rerun finds the
shard without a camera and calibrates it without decoding the video again.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from camless_wild.camera.calib_windows import gray_frame
from camless_wild.camera.selfcalib import self_calibrate
from camless_wild.camera.video_cameras import camera_K
from camless_wild.data.frames import apply_plan, crop_to_source, encode_jpeg, plan_cover_crop
from camless_wild.data.manifest import read_manifest, write_manifest
from camless_wild.data.shards import SHARD_DIR, VIDEO_CAMERA, ShardReader, write_camera
from camless_wild.errors import DataError
from camless_wild.static_mask import find_static


def has_camera(attrs: dict) -> bool:
    """Whether a shard's attributes hold a self-calibrated camera."""

    return isinstance(attrs.get(VIDEO_CAMERA), dict)


def calibrate_shard(path: Path, threads: int = 2) -> dict:
    """Self-calibrate the video of a committed shard from its stored frames, its static parts (static_mask.py) kept out,
    and store the camera and the mask in the shard; the camera as a dict (VideoCamera.as_dict). sfm.SfmUnavailable when pycolmap cannot be loaded."""

    with ShardReader(path) as r:
        mask = find_static(lambda i: gray_frame(r.jpeg(i)), r.n_frames)
        camera = self_calibrate(r.jpeg, r.array("segment"), r.size, threads=threads, mask=mask).as_dict()
    write_camera(path, camera, mask)
    return camera


def calibrate_dataset(folder: Path, force: bool = False, threads: int = 2, on_done=None) -> list:
    """Calibrate the shards of a dataset folder (ingest's or kitti prepare's) that have no camera yet (every one with
    force), from their stored frames, and bring manifest.csv up to date after each; resumable like ingest. The
    manifest rows of the calibrated shards; on_done(row) after each."""

    folder = Path(folder)
    manifest = folder / "manifest.csv"
    rows = read_manifest(manifest)
    if not (folder / SHARD_DIR).is_dir() or not rows:
        raise DataError(
            f"{folder} is not a dataset folder (no {SHARD_DIR}/ and manifest.csv); give a folder made by "
            "camless ingest or camless kitti prepare, or a video file"
        )
    done = []
    for row in rows.values():
        if row.status != "ok" or not row.shard:
            continue
        path = folder / row.shard
        with ShardReader(path) as r:
            existing = r.video_camera
        if existing is not None and not force:
            row.set_camera(existing)
            continue
        row.set_camera(calibrate_shard(path, threads))
        write_manifest(manifest, list(rows.values()))
        done.append(row)
        if on_done:
            on_done(row)
    write_manifest(manifest, list(rows.values()))
    return done


def self_calibrate_images(
    read_rgb, n: int, src_size: tuple[int, int], size: tuple[int, int] = (640, 192), threads: int = 0
) -> dict:
    """The self-calibration of an image sequence (`read_rgb(i)` the RGB frame i of n, all of src_size), on frames
    resized to cover `size` and centre-cropped as ingest stores them; the camera's fields and `normalized`, its K
    (fx/W, fy/H, cx/W, cy/H) in the original frames, None when undetermined. Frames are read only for the windows."""

    w0, h0 = src_size
    plan = plan_cover_crop(w0, h0, *size)

    def jpeg(i: int) -> bytes:
        return encode_jpeg(apply_plan(np.ascontiguousarray(read_rgb(i)[..., ::-1]), plan)).tobytes()

    cam = self_calibrate(jpeg, np.zeros(n, np.int32), size, threads or os.cpu_count() or 1).as_dict()
    out = {**cam, "normalized": None}
    if cam["f_norm"] is not None:
        k = np.array([camera_K(cam, size)])
        out["normalized"] = [float(x) for x in crop_to_source(k, (w0, h0), plan.scale, plan.crop)[0]]
    return out
