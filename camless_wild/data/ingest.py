"""Ingest: sources -> static-filtered, resized and cropped frames -> one HDF5 shard per source + manifest.

`process_source` is the per-source task (download, probe, decode and filter, write); it runs in this process, a worker
process (data/executors.py) or on a Dask worker and returns a manifest row. The parent alone writes manifest.csv and
stats.json, and resumes through data/resume.py.
"""

from __future__ import annotations

import functools
import os
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from camless_wild.data import executors, resume
from camless_wild.data.download import DownloadOptions, download
from camless_wild.data.frames import encode_jpeg
from camless_wild.data.manifest import ManifestRow, write_stats
from camless_wild.data.motion import MotionFilter, MotionOptions
from camless_wild.data.shards import SHARD_DIR, ShardWriter
from camless_wild.data.sources import Source
from camless_wild.data.video import DecodeStats, check_geometry, check_truncation, iter_subsampled, prefetch, probe
from camless_wild.errors import ConfigError, SourceError

RAW_DIR = "raw"


@dataclass(frozen=True)
class IngestOptions:
    fps: float = 10.0
    width: int = 640
    height: int = 192
    motion: MotionOptions = field(default_factory=MotionOptions)
    download: DownloadOptions = field(default_factory=DownloadOptions)
    keep_raw: bool = False
    decode_threads: int = 0  # per source; 0: cores / workers for the local pool, FFmpeg's choice on Dask
    prefetch: bool = True  # decode in a thread ahead of the per-frame work (pays off when a core is spare)
    calibrate: bool = True  # self-calibrate each ok source's camera from its stored frames (data/camera_stage.py)
    calib_threads: int = 0  # per source; 0: cores / workers

    def validate(self) -> IngestOptions:
        """ConfigError for options no source could satisfy; returns self."""
        if not self.fps > 0:
            raise ConfigError(f"--fps must be positive, not {self.fps}")
        for name, v in (("width", self.width), ("height", self.height)):
            if v <= 0 or v % 32:
                raise ConfigError(
                    f"--size: the {name} must be a positive multiple of 32 (the encoder downsamples 32x), not {v}"
                )
        if self.motion.min_motion < 0:
            raise ConfigError(f"--min-motion must be >= 0, not {self.motion.min_motion}")
        if self.motion.min_segment < 3:
            raise ConfigError(
                f"the minimum segment must be >= 3 frames (a training triplet), not {self.motion.min_segment}"
            )
        if self.decode_threads < 0:
            raise ConfigError(f"decode threads must be >= 0, not {self.decode_threads}")
        cookies = self.download.cookies
        if cookies is not None and not Path(cookies).is_file():
            raise ConfigError(f"cookies file {cookies} does not exist; export your browser cookies in Netscape format")
        return self

    def describe(self) -> dict:
        d = asdict(self)
        d["download"].pop("cookies", None)  # a path to secrets does not belong in stats
        return d


@dataclass
class FilterCounts:
    candidates: int = 0  # frames at the sampling rate
    static: int = 0  # dropped for too little motion
    kept: int = 0  # written (in segments of >= min_segment frames)


def _segment_flush(writer: ShardWriter, seg: dict, min_len: int) -> int:
    if len(seg["jpeg"]) >= min_len:
        writer.add_segment(seg["jpeg"], seg["t"], seg["idx"], seg["motion"])
        n = len(seg["jpeg"])
    else:
        n = 0
    for v in seg.values():
        v.clear()
    return n


def filter_into(
    frames: Iterator[tuple[float, int, object]],
    stats: DecodeStats,
    motion: MotionOptions,
    writer: ShardWriter,
    on_frames: Callable[[int], None] | None = None,
) -> FilterCounts:
    """The decode-and-filter loop: (t, source index, BGR frame) in time order -> moving segments appended to writer.

    A decode error (frames lost) or a cut/gap/static run ends a segment; segments shorter than motion.min_segment are dropped.
    """
    mf = MotionFilter(motion)
    seg: dict[str, list] = {"jpeg": [], "t": [], "idx": [], "motion": []}
    n = FilterCounts()
    last_report = errors_seen = 0
    for t, idx, img in frames:
        n.candidates += 1
        if stats.decode_errors != errors_seen:  # frames were lost: no temporal neighbour across the hole
            errors_seen = stats.decode_errors
            mf.reset()
        d = mf.update(img, t)
        if d.new_segment:
            n.kept += _segment_flush(writer, seg, motion.min_segment)
        if d.keep:
            seg["jpeg"].append(encode_jpeg(img))
            seg["t"].append(t)
            seg["idx"].append(idx)
            seg["motion"].append(d.motion)
        elif d.reason == "static":
            n.static += 1
        if on_frames and stats.n_decoded - last_report >= 50:
            on_frames(stats.n_decoded - last_report)
            last_report = stats.n_decoded
    n.kept += _segment_flush(writer, seg, motion.min_segment)
    if on_frames:
        on_frames(stats.n_decoded - last_report)
    return n


def sidecar_attrs(video: Path, plan) -> dict:
    """Hook for sources with ground truth next to the video (the synthetic world); none for plain videos."""
    from camless_wild.data import sidecar

    return sidecar.attrs_for(video, plan)


def sidecar_datasets(video: Path, plan, source_index) -> dict:
    from camless_wild.data import sidecar

    return sidecar.datasets_for(video, plan, source_index)


def process_source(
    src: Source,
    out: str | Path,
    options: IngestOptions,
    on_frames: Callable[[int], None] | None = None,
    reuse_shard: bool = True,
) -> ManifestRow:
    """The task of one source, by stage: the shard (make_shard, skipped when an interrupted run already committed it and
    reuse_shard), then its camera (camera_stage, with options.calibrate). Never raises for bad input; sfm.SfmUnavailable
    when calibration is asked for and pycolmap cannot be loaded (the shard stays, a rerun calibrates it)."""
    t0 = time.time()
    row = resume.row_from_shard(src, out) if reuse_shard else None
    if row is None:
        row = make_shard(src, out, options, on_frames)
    if row.status == "ok" and options.calibrate:
        from camless_wild.data.camera_stage import calibrate_shard

        threads = options.calib_threads or os.cpu_count() or 1
        row.set_camera(calibrate_shard(Path(out) / row.shard, threads))
        row.seconds = time.time() - t0
    return row


def make_shard(
    src: Source, out: str | Path, options: IngestOptions, on_frames: Callable[[int], None] | None = None
) -> ManifestRow:
    """Download (URLs), decode, subsample, resize+crop, drop static frames, write the shard. Never raises for bad input."""
    import cv2

    cv2.setNumThreads(1)  # determinism, and the parallelism is across sources
    out = Path(out)
    t0 = time.time()
    row = ManifestRow(uid=src.uid, source=src.source, status="ok", attempts=1)
    writer = None
    downloaded: Path | None = None
    try:
        if src.kind == "refused":
            raise SourceError("download_failed", src.reason)
        if src.kind == "url":
            downloaded = download(src.source, src.uid, out / RAW_DIR, options.download)
            path = downloaded
        else:
            path = Path(src.source)
            if not path.exists():
                raise SourceError("unavailable", f"{path} does not exist; fix the path in the list or remove it")
            if not path.is_file():
                raise SourceError("invalid_video", f"{path} is not a file")
        name = src.source.rsplit("/", 1)[-1]
        info = probe(path, name)
        plan = check_geometry(info, name, options.width, options.height)
        attrs = {
            "source": src.source,
            "uid": src.uid,
            "kind": "wild",
            "fps": options.fps,
            "source_fps": info.fps,
            "source_size": [info.width, info.height],
            "crop": list(plan.crop),
            "resize_scale": plan.scale[0],
            "resized_size": [plan.resized_w, plan.resized_h],
            "codec": info.codec,
            **options.motion.as_attrs(),
        }
        attrs.update(sidecar_attrs(path, plan))
        stats = DecodeStats()
        writer = ShardWriter(resume.shard_path(out, src), attrs)
        frames = iter_subsampled(path, options.fps, plan, stats, info.rotation, options.decode_threads)
        if options.prefetch:
            frames = prefetch(frames)
        counts = filter_into(frames, stats, options.motion, writer, on_frames)
        n_candidates, n_static, kept = counts.candidates, counts.static, counts.kept
        row.n_decoded = stats.n_decoded
        check_truncation(info, stats, name)
        if n_candidates < options.motion.min_segment:
            raise SourceError(
                "too_short",
                f"{name} gives only {n_candidates} frames at {options.fps:g} fps "
                f"(need {options.motion.min_segment}); use longer clips",
            )
        if kept == 0:
            if n_static >= 0.5 * n_candidates:
                raise SourceError(
                    "too_static",
                    f"{name}: {n_static} of {n_candidates} frames move less than "
                    f"{options.motion.min_motion:g} px; no moving segment of >= {options.motion.min_segment} frames",
                )
            raise SourceError(
                "too_short",
                f"{name}: no segment of >= {options.motion.min_segment} moving frames "
                f"between scene cuts ({n_candidates} frames at {options.fps:g} fps)",
            )
        row.n_kept, row.n_segments = kept, writer.segments
        row.seconds = time.time() - t0
        notes = []
        if stats.decode_errors:
            notes.append(f"{stats.decode_errors} damaged packets skipped")
        notes += stats.notes
        row.error = "; ".join(notes)
        extra = sidecar_datasets(path, plan, writer.source_index) if attrs.get("kind") == "synthetic" else {}
        for key, value in extra.items():
            writer.add_dataset(key, value)
        writer.commit(
            {
                "n_decoded": stats.n_decoded,
                "n_candidates": n_candidates,
                "n_static": n_static,
                "decode_errors": stats.decode_errors,
                "seconds": row.seconds,
                "note": row.error,
            }
        )
        writer = None
        row.shard = str(Path(SHARD_DIR) / f"{src.uid}.h5")
    except SourceError as e:
        row.status, row.error = e.status, " ".join(str(e).split())
    except Exception as e:  # a bug or an unexpected library failure costs only this source
        tb = traceback.extract_tb(e.__traceback__)[-1]
        row.status = "invalid_video"
        row.error = (
            f"unexpected {type(e).__name__}: {str(e)[:200]} (at {Path(tb.filename).name}:{tb.lineno}); please report it"
        )
    finally:
        if writer is not None:
            writer.abort()
        if (
            downloaded is not None
            and not options.keep_raw
            and row.status in ("ok", "invalid_video", "truncated", "too_static", "too_short")
        ):
            downloaded.unlink(missing_ok=True)
    if row.status != "ok":
        row.n_kept = row.n_segments = 0
        row.shard = ""
    row.seconds = time.time() - t0
    return row


def _task(
    src: Source, on_frames: Callable[[int], None] | None, out: str, options: IngestOptions, reuse_shard: bool
) -> ManifestRow:
    return process_source(src, out, options, on_frames, reuse_shard)


def ingest(
    sources: list[Source],
    out: Path,
    options: IngestOptions = IngestOptions(),
    workers: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
    retry_failed: bool = False,
    force: bool = False,
    on_resume: Callable[[resume.Resume], None] | None = None,
    on_done: Callable[[ManifestRow], None] | None = None,
    on_frames: Callable[[int], None] | None = None,
) -> tuple[list[ManifestRow], dict]:
    """Run (or resume) an ingest into `out`. Returns the manifest rows of this run's sources and the stats."""
    options.validate()
    if executor not in executors.EXECUTORS:
        raise ConfigError(f"--executor must be one of {', '.join(executors.EXECUTORS)}, not '{executor}'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    resume.clean_temporaries(out, (f"{RAW_DIR}/*.part", f"{RAW_DIR}/*.ytdl"))
    matches = None
    if options.calibrate:
        from camless_wild import sfm
        from camless_wild.data.camera_stage import has_camera

        sfm.load_pycolmap()  # SfmUnavailable before any work, naming the package
        matches = has_camera  # a shard without its camera is not done: its task calibrates it
    work = resume.scan(sources, out, retry_failed, force, matches)
    if on_resume:
        on_resume(work)
    rec = resume.Recorder(out, sources, work)
    rec.flush()

    def done(src: Source, row: ManifestRow) -> None:
        rec.record(row)
        if on_done:
            on_done(row)

    def failed(src: Source, message: str) -> None:
        done(src, ManifestRow(uid=src.uid, source=src.source, status="invalid_video", attempts=1, error=message))

    if options.decode_threads == 0 and executor == "local":
        busy = max(1, min(workers, len(work.todo) or 1))
        cores = os.cpu_count() or 1
        # one worker alone: a frame thread more than the cores (FFmpeg's own auto) keeps the decoder going while the
        # filter runs; on 2 cores 2.88 -> 2.56 s for the benchmark clip (BENCHMARKS.md, "ingest at the decode limit")
        threads = cores + 1 if busy == 1 else max(1, cores // busy)
        options = replace(options, decode_threads=threads, prefetch=options.prefetch and busy < cores)
        if options.calib_threads == 0:
            options = replace(options, calib_threads=max(1, cores // busy))
    if work.todo:
        task = functools.partial(_task, out=str(out), options=options, reuse_shard=not force)
        executors.run(
            executor, task, work.todo, workers, done, failed, on_frames, scheduler, key=lambda s: f"ingest-{s.uid}"
        )
    rows = rec.ordered()
    stats = write_stats(out / "stats.json", rows, options.describe(), time.time() - t0)
    wanted = {s.uid for s in sources}
    return [r for r in rows if r.uid in wanted], stats
