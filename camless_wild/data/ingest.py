"""Ingest: sources -> static-filtered, resized and cropped frames -> one HDF5 shard per source + manifest.

`process_source` is the per-source task (download, probe, decode and filter, write); it runs in this process, a worker
process (data/executors.py) or on a Dask worker and returns a manifest row. The parent alone writes manifest.csv and
stats.json, and resumes through data/resume.py.
"""

from __future__ import annotations

import functools
import math
import os
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2

from camless_wild.camera import sfm
from camless_wild.data import executors, resume, sidecar
from camless_wild.data.camera_stage import calibrate_shard, has_camera
from camless_wild.data.download import RAW_DIR, DownloadOptions, Fetched, fetch
from camless_wild.data.frames import encode_jpeg
from camless_wild.data.manifest import ManifestRow, write_stats
from camless_wild.data.motion import MotionFilter, MotionOptions
from camless_wild.data.shards import SHARD_DIR, ShardWriter
from camless_wild.data.sources import Source
from camless_wild.data.video import DecodeStats, check_geometry, check_truncation, iter_subsampled, prefetch, probe
from camless_wild.errors import ConfigError, SourceError
from camless_wild.io import refused_write, refused_write_error
from camless_wild.options import EXECUTORS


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
    ground_truth: bool = True  # the synthetic world's sidecar (attributes, depth, poses) into the shard; calibrate
    # reads none of it (5 s of its 8 s shard on a synthetic street, and the import of torch)

    def validate(self) -> IngestOptions:
        """ConfigError for options no source could satisfy; returns self."""
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"--fps must be a positive finite number, not {self.fps}")
        for name, v in (("width", self.width), ("height", self.height)):
            if v <= 0 or v % 32:
                raise ConfigError(
                    f"--size: the {name} must be a positive multiple of 32 (the encoder downsamples 32x), not {v}"
                )
        if not self.motion.min_motion >= 0:  # NaN too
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
        threads = options.calib_threads or os.cpu_count() or 1
        row.set_camera(calibrate_shard(Path(out) / row.shard, threads))
        row.seconds = time.time() - t0
    return row


def shard_attrs(src: Source, info, plan, options: IngestOptions) -> dict:
    """What the shard records about its source and the resize-and-crop plan."""
    return {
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


def check_counts(name: str, counts: FilterCounts, options: IngestOptions) -> None:
    """The filter's verdict on a whole source: SourceError too_short / too_static when no training triplet is left."""
    m = options.motion
    if counts.candidates < m.min_segment:
        raise SourceError(
            "too_short",
            f"{name} gives only {counts.candidates} frames at {options.fps:g} fps (need {m.min_segment}); use longer clips",
        )
    if counts.kept == 0:
        if counts.static >= 0.5 * counts.candidates:
            raise SourceError(
                "too_static",
                f"{name}: {counts.static} of {counts.candidates} frames move less than {m.min_motion:g} px; no moving "
                f"segment of >= {m.min_segment} frames",
            )
        raise SourceError(
            "too_short",
            f"{name}: no segment of >= {m.min_segment} moving frames between scene cuts ({counts.candidates} frames at "
            f"{options.fps:g} fps)",
        )


def error_row(row: ManifestRow, e: Exception) -> None:
    """A failure as the source's manifest status: SourceError's own, anything else invalid_video saying where."""
    if isinstance(e, SourceError):
        row.status, row.error = e.status, " ".join(str(e).split())
        return
    tb = traceback.extract_tb(e.__traceback__)[-1]
    row.status = "invalid_video"
    row.error = (
        f"unexpected {type(e).__name__}: {str(e)[:200]} (at {Path(tb.filename).name}:{tb.lineno}); please report it"
    )


@dataclass
class _Shard:
    """One source's shard in the making: what each stage of make_shard hands to the next."""

    src: Source
    out: Path
    options: IngestOptions
    on_frames: Callable[[int], None] | None
    row: ManifestRow
    t0: float
    fetched: Fetched | None = None
    info: object = None  # video.VideoInfo
    plan: object = None  # frames.CropPlan
    stats: DecodeStats = field(default_factory=DecodeStats)
    writer: ShardWriter | None = None
    counts: FilterCounts | None = None


def _fetch(s: _Shard) -> None:
    s.fetched = fetch(s.src, s.out, s.options.download)
    s.info = probe(s.fetched.path, s.fetched.name)


def _plan(s: _Shard) -> None:

    s.plan = check_geometry(s.info, s.fetched.name, s.options.width, s.options.height)
    truth = sidecar.attrs_for(s.fetched.path, s.plan) if s.options.ground_truth else {}
    attrs = {**shard_attrs(s.src, s.info, s.plan, s.options), **truth}
    s.writer = ShardWriter(resume.shard_path(s.out, s.src), attrs)


def _decode(s: _Shard) -> None:
    o = s.options
    frames = iter_subsampled(s.fetched.path, o.fps, s.plan, s.stats, s.info.rotation, o.decode_threads)
    s.counts = filter_into(prefetch(frames) if o.prefetch else frames, s.stats, o.motion, s.writer, s.on_frames)
    s.row.n_decoded = s.stats.n_decoded


def _check(s: _Shard) -> None:
    check_truncation(s.info, s.stats, s.fetched.name)
    check_counts(s.fetched.name, s.counts, s.options)
    s.row.n_kept, s.row.n_segments = s.counts.kept, s.writer.segments
    notes = ([f"{s.stats.decode_errors} damaged packets skipped"] if s.stats.decode_errors else []) + s.stats.notes
    s.row.error = "; ".join(notes)


def _ground_truth(s: _Shard) -> None:
    if not s.options.ground_truth:
        return
    for key, value in sidecar.datasets_for(s.fetched.path, s.plan, s.writer.source_index).items():
        s.writer.add_dataset(key, value)


def _commit(s: _Shard) -> None:
    s.row.seconds = time.time() - s.t0
    n = s.counts
    s.writer.commit(
        {
            "n_decoded": s.stats.n_decoded,
            "n_candidates": n.candidates,
            "n_static": n.static,
            "decode_errors": s.stats.decode_errors,
            "seconds": s.row.seconds,
            "note": s.row.error,
        }
    )
    s.writer = None
    s.row.shard = str(Path(SHARD_DIR) / f"{s.src.uid}.h5")


# make_shard's stages, in order: each takes the _Shard and fills in what the next needs; the first that raises ends it
STAGES: tuple[tuple[str, Callable[[_Shard], None]], ...] = (
    ("fetch", _fetch),  # download or find the file; probe it
    ("plan", _plan),  # check the geometry, plan the resize and crop, open the writer
    ("decode", _decode),  # decode at fps, resize and crop, drop static frames, write the moving segments
    ("check", _check),  # cut short? too short or too static? the damage noted
    ("ground truth", _ground_truth),  # the synthetic world's sidecar datasets (none for plain videos)
    ("commit", _commit),  # the shard renamed into place
)


def make_shard(
    src: Source, out: str | Path, options: IngestOptions, on_frames: Callable[[int], None] | None = None
) -> ManifestRow:
    """The shard of one source, by the named STAGES. Never raises for bad input: the row says what went wrong. A write
    the disk refuses is not the video's fault: OutputError, which stops the whole ingest (executors.py)."""

    cv2.setNumThreads(1)  # determinism, and the parallelism is across sources
    out = Path(out)
    s = _Shard(
        src, out, options, on_frames, ManifestRow(uid=src.uid, source=src.source, status="ok", attempts=1), time.time()
    )
    row = s.row
    refused = None
    try:
        for _, stage in STAGES:
            stage(s)
    except Exception as e:  # bad input, or a bug / an unexpected library failure: either costs only this source
        refused = refused_write(e)
        if refused is None:
            error_row(row, e)
    finally:
        if s.writer is not None:
            s.writer.abort()
        done = refused is None and row.status in ("ok", "invalid_video", "truncated", "too_static", "too_short")
        if s.fetched is not None and s.fetched.downloaded is not None and not options.keep_raw and done:
            s.fetched.downloaded.unlink(missing_ok=True)
    if refused is not None:  # the disk's fault, not the video's: the whole ingest stops, this source stays to do
        shard = resume.shard_path(out, src)
        raise refused_write_error(shard, refused, "rerun the same command: the sources already done are kept")
    if row.status != "ok":
        row.n_kept = row.n_segments = 0
        row.shard = ""
    row.seconds = time.time() - s.t0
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
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, not '{executor}'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    resume.clean_temporaries(out, (f"{RAW_DIR}/*.part", f"{RAW_DIR}/*.ytdl"))
    matches = None
    if options.calibrate:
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
        # filter runs; on 2 cores 2.88 -> 2.56 s for the benchmark clip (docs/history/ingest.md, "Ingest at the decode limit")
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
