"""`camless kitti prepare`: one shard per drive and camera, each split target with its -1/+1 neighbours.

Runs through the same resume (data/resume.py) and executors (data/executors.py) as ingest.
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from camless_wild.camera import sfm
from camless_wild.data import executors, resume
from camless_wild.data.camera_stage import calibrate_shard, has_camera
from camless_wild.data.frames import CropPlan, apply_plan, encode_jpeg, plan_direct, plan_width_crop
from camless_wild.data.kitti.layout import SPLITS, KittiRaw, SplitLine, normalise_K, raw_intrinsics, read_split
from camless_wild.data.manifest import ManifestRow, write_stats
from camless_wild.data.resume import shard_path
from camless_wild.data.shards import SHARD_DIR, ShardWriter, read_attrs
from camless_wild.errors import DataError
from camless_wild.geometry import adjust_intrinsics
from camless_wild.io import refused_write, refused_write_error
from camless_wild.options import KITTI_RESIZES


def crop_plan(resize: str, src_w: int, src_h: int, out_w: int, out_h: int) -> CropPlan:
    """--resize crop (width kept, centre crop of the height: in the wild) or direct (stretch: monodepth2)."""
    if resize == "direct":
        return plan_direct(src_w, src_h, out_w, out_h)
    if resize == "crop":
        plan = plan_width_crop(src_w, src_h, out_w, out_h)
        if plan is None:
            raise DataError(
                f"a {src_w}x{src_h} image cannot fill a {out_w}x{out_h} crop at width {out_w}; use --resize direct"
            )
        return plan
    raise DataError(f"--resize must be one of {', '.join(KITTI_RESIZES)}, not '{resize}'")


def segments_of(indices: list[int]) -> list[list[int]]:
    """Sorted frame indices -> runs of consecutive indices."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


@dataclass(frozen=True)
class DriveJob:
    """One drive and camera of a split: the resume item of kitti prepare."""

    folder: str
    cam: int
    targets: tuple[int, ...]

    @property
    def uid(self) -> str:
        return hashlib.sha1(f"kitti:{self.folder}:{self.cam}".encode()).hexdigest()[:16]

    @property
    def source(self) -> str:
        return f"{self.folder} image_0{self.cam}"

    @property
    def shard_name(self) -> str:
        return f"{self.folder.split('/')[-1]}_{self.cam:02d}"


def drive_jobs(kitti: KittiRaw, lines: list[SplitLine]) -> list[DriveJob]:
    """Group split lines per (drive, camera); a clear error when drives named by the split are missing."""
    groups: dict[tuple[str, int], list[int]] = {}
    for ln in lines:
        groups.setdefault((ln.folder, ln.cam), []).append(ln.frame)
    missing = sorted({f for (f, c) in groups if not (kitti.root / f / f"image_0{c}" / "data").is_dir()})
    if missing:
        raise DataError(
            f"{len(missing)} of {len({f for f, _ in groups})} drives named by the split are missing under {kitti.root}: "
            f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}; download them or use a split file that "
            f"lists only the drives you have"
        )
    return [DriveJob(f, c, tuple(sorted(set(t)))) for (f, c), t in sorted(groups.items())]


def prepare_drive(
    job: DriveJob,
    on_frames,
    kitti_root: str,
    out: str,
    resize: str,
    width: int,
    height: int,
    split_name: str,
    calibrate: bool = True,
    reuse_shard: bool = True,
    calib_threads: int = 1,
) -> ManifestRow:
    """The task of one drive and camera, by stage: its shard (drive_shard; kept when an interrupted run committed it with
    the same options and reuse_shard), then with `calibrate` the drive's self-calibrated camera from the stored frames,
    as for any video (data/camera_stage.py; KITTI's calibration files stay metadata for evaluation)."""
    t0 = time.time()
    row = None
    if reuse_shard:
        row = resume.row_from_shard(job, Path(out), same_options(split_name, resize, width, height))
    if row is None:
        row = drive_shard(job, on_frames, kitti_root, out, resize, width, height, split_name)
    if row.status == "ok" and calibrate:
        row.set_camera(calibrate_shard(Path(out) / row.shard, calib_threads))
        row.seconds = time.time() - t0
    return row


def same_options(split_name: str, resize: str, width: int, height: int):
    """Whether a shard's attributes say it was prepared with these options (the resume test of kitti prepare)."""

    def check(a: dict) -> bool:
        return (
            a.get("split") == split_name
            and a.get("resize") == resize
            and list(a.get("crop", []))[2:] == [width, height]
        )

    return check


def drive_shard(
    job: DriveJob, on_frames, kitti_root: str, out: str, resize: str, width: int, height: int, split_name: str
) -> ManifestRow:
    """One shard for one drive and camera: targets with both neighbours, stored as segments of consecutive frames.

    Raises DataError for unreadable images (the whole prepare stops: a damaged KITTI tree is the user's to fix).
    """
    cv2.setNumThreads(1)
    t0 = time.time()
    kitti = KittiRaw(Path(kitti_root))
    avail = kitti.frames_available(job.folder, job.cam)
    kept_targets = [t for t in job.targets if t - 1 in avail and t in avail and t + 1 in avail]
    skipped = len(job.targets) - len(kept_targets)
    needed = sorted({i for t in kept_targets for i in (t - 1, t, t + 1)})
    if not needed:
        return ManifestRow(
            uid=job.uid,
            source=job.source,
            status="too_short",
            attempts=1,
            seconds=time.time() - t0,
            error=f"none of {len(job.targets)} targets has both neighbour frames",
        )
    K, size = raw_intrinsics(kitti.root / job.folder.split("/")[0], job.cam)
    first = cv2.imread(str(avail[needed[0]]), cv2.IMREAD_COLOR)
    src_h, src_w = first.shape[:2]
    plan = crop_plan(resize, src_w, src_h, width, height)
    norm = adjust_intrinsics(normalise_K(K, (src_w, src_h)), (src_w, src_h), plan.scale, plan.crop)
    stamps = kitti.timestamps(job.folder, job.cam)
    attrs = {
        "source": str(kitti.root / job.folder),
        "uid": job.uid,
        "kind": "kitti",
        "fps": 10.0,
        "source_size": [src_w, src_h],
        "crop": list(plan.crop),
        "resize_scale": plan.scale[0],
        "resize_scale_xy": list(plan.scale),
        "resize": resize,
        "resized_size": [plan.resized_w, plan.resized_h],
        "intrinsics_normalized": list(norm),
        "intrinsics_source_normalized": list(normalise_K(K, (src_w, src_h))),
        "split": split_name,
        "camera": job.cam,
        "drive": job.folder,
        "n_targets": len(job.targets),
        "n_skipped_targets": skipped,
    }
    writer = ShardWriter(shard_path(Path(out), job), attrs)
    targets = set(kept_targets)
    is_target = []
    try:
        for run in segments_of(needed):
            jpegs, ts = [], []
            for i in run:
                img = first if i == needed[0] else cv2.imread(str(avail[i]), cv2.IMREAD_COLOR)
                if img is None:
                    raise DataError(f"{avail[i]} cannot be read as an image; re-extract that drive")
                if img.shape[:2] != (src_h, src_w):
                    raise DataError(f"{avail[i]} is {img.shape[1]}x{img.shape[0]}, unlike the drive's {src_w}x{src_h}")
                jpegs.append(encode_jpeg(apply_plan(img, plan)))
                ts.append(stamps[i] if stamps and i < len(stamps) else i / 10.0)
                is_target.append(i in targets)
            writer.add_segment(jpegs, ts, list(run), [float("nan")] * len(run))
            if on_frames:
                on_frames(len(run))
        writer.add_dataset("is_target", np.array(is_target, dtype=np.uint8))
        path = writer.commit({"seconds": time.time() - t0})
    except BaseException as e:
        writer.abort()
        refused = refused_write(e)
        if refused is not None:  # a full disk: the whole prepare stops with one line (data/executors.py)
            then = "rerun the same command: the drives already prepared are kept"
            raise refused_write_error(writer.path, refused, then) from None
        raise
    return ManifestRow(
        uid=job.uid,
        source=job.source,
        status="ok",
        attempts=1,
        n_decoded=len(needed),
        n_kept=len(needed),
        n_segments=writer.segments,
        shard=str(Path(SHARD_DIR) / path.name),
        seconds=time.time() - t0,
    )


@dataclass
class DriveSummary:
    """A line of the prepare table: a drive and camera, its targets, the ones skipped, the frames stored."""

    source: str
    n_targets: int
    n_skipped: int
    n_frames: int
    shard: str
    calib_status: str = ""
    f_norm: float | None = None


def prepare(
    root: Path,
    split: str,
    out: Path,
    resize: str = "crop",
    size: tuple[int, int] = (640, 192),
    workers: int = 1,
    force: bool = False,
    on_jobs=None,
    on_done=None,
    calibrate: bool = True,
) -> tuple[list[DriveSummary], dict]:
    """`camless kitti prepare`: one shard per drive and camera under out/shards, plus manifest.csv and stats.json; with
    calibrate, each drive's camera self-calibrated from its stored frames.

    Resumable: a shard of the same split, resize and size is kept (and calibrated if it has no camera yet). on_jobs(n)
    is told the number of drives first.
    """

    kitti = KittiRaw(root)
    lines = read_split(split)
    if any(ln.folder.isdigit() for ln in lines):
        raise DataError(f"split {split} is an odometry split; kitti prepare reads KITTI raw drives (DATE/DRIVE lines)")
    jobs = drive_jobs(kitti, lines)
    if on_jobs:
        on_jobs(len(jobs))
    out = Path(out)
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    resume.clean_temporaries(out)
    t0 = time.time()
    w, h = size
    split_name = split if split in SPLITS else Path(split).name

    same = same_options(split_name, resize, w, h)
    matches = same
    if calibrate:
        sfm.load_pycolmap()  # SfmUnavailable before any work, naming the package

        def matches(a: dict) -> bool:
            return same(a) and has_camera(a)

    work = resume.scan(jobs, out, retry_failed=True, force=force, matches=matches)
    rec = resume.Recorder(out, jobs, work)
    rec.flush()
    for job in jobs:
        if job not in work.todo and on_done:
            on_done(rec.rows[job.uid])

    def done(job: DriveJob, row: ManifestRow) -> None:
        rec.record(row)
        if on_done:
            on_done(row)

    def failed(job: DriveJob, message: str) -> None:
        raise DataError(f"kitti prepare of {job.source} failed: {message}")

    busy = max(1, min(workers, len(work.todo) or 1))
    task = functools.partial(
        prepare_drive,
        kitti_root=str(kitti.root),
        out=str(out),
        resize=resize,
        width=w,
        height=h,
        split_name=split_name,
        calibrate=calibrate,
        reuse_shard=not force,
        calib_threads=max(1, (os.cpu_count() or 1) // busy),
    )
    executors.run("local", task, work.todo, workers if len(work.todo) > 1 else 1, done, failed)
    mine = {j.uid for j in jobs}
    rows = [r for r in rec.ordered() if r.uid in mine]
    summaries = []
    for job, r in zip(jobs, rows):
        if r.shard:
            a = read_attrs(out / r.shard)
            summaries.append(
                DriveSummary(
                    job.source,
                    int(a["n_targets"]),
                    int(a["n_skipped_targets"]),
                    int(a["n_frames"]),
                    r.shard,
                    r.calib_status,
                    r.f_norm,
                )
            )
        else:
            summaries.append(DriveSummary(job.source, len(job.targets), len(job.targets), 0, ""))
    stats = write_stats(
        out / "stats.json",
        rec.ordered(),
        {"kind": "kitti", "split": split_name, "resize": resize, "size": [w, h]},
        time.time() - t0,
    )
    stats["n_targets"] = sum(x.n_targets for x in summaries)
    stats["n_skipped_targets"] = sum(x.n_skipped for x in summaries)
    return summaries, stats
