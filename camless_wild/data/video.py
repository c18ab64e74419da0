"""Video decoding with PyAV: validation, truncation detection, timestamp subsampling, resize and crop."""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np

from camless_wild.data.frames import CropPlan, apply_plan, plan_width_crop
from camless_wild.errors import SourceError

VIDEO_EXTENSIONS = {".mp4", ".mkv", ".webm", ".mov", ".avi", ".m4v", ".mpg", ".mpeg", ".ts", ".flv", ".3gp", ".wmv"}


@dataclass
class VideoInfo:
    width: int  # as displayed (rotation applied)
    height: int
    codec: str
    fps: float
    declared_frames: int  # from the container (0 when unknown)
    duration_s: float
    rotation: int = 0


@dataclass
class DecodeStats:
    n_decoded: int = 0
    decode_errors: int = 0
    notes: list[str] = field(default_factory=list)


def _open(path: Path, name: str | None = None):
    name = name or path.name
    try:
        return av.open(str(path), metadata_errors="ignore")
    except av.error.InvalidDataError:
        size = path.stat().st_size if path.exists() else 0
        if size == 0:
            raise SourceError(
                "invalid_video", f"{name} is empty (0 bytes); re-download it or remove it from the list"
            ) from None
        head = path.read_bytes()[:64]
        if head[4:8] == b"ftyp":
            raise SourceError(
                "truncated", f"{name} is an MP4 without its index (moov atom): the file was cut short; re-download it"
            ) from None
        raise SourceError(
            "invalid_video", f"{name} is not a video FFmpeg can read ({size} bytes); check the URL or file"
        ) from None
    except av.error.FFmpegError as e:
        raise SourceError(
            "invalid_video", f"{name} cannot be opened ({e.__class__.__name__}: {e.strerror or e}); check the file"
        ) from None


def probe(path: Path, name: str | None = None) -> VideoInfo:
    """Open and validate: a video stream with a known size and frame rate."""
    with _open(path, name) as c:
        return _info(c, name or path.name)


def _info(c, name: str) -> VideoInfo:
    if not c.streams.video:
        raise SourceError("invalid_video", f"{name} has no video stream (audio or data only); use a video file")
    s = c.streams.video[0]
    w, h = s.codec_context.width, s.codec_context.height
    if not w or not h:
        raise SourceError("invalid_video", f"{name}: the video stream has no frame size; the file is damaged")
    rate = s.average_rate or s.guessed_rate or s.base_rate
    fps = float(rate) if rate else 0.0
    duration = (
        float(s.duration * s.time_base) if s.duration and s.time_base else (c.duration / 1e6 if c.duration else 0.0)
    )
    declared = int(s.frames or 0)
    if not declared and duration and fps:
        declared = int(round(duration * fps))
    rotation = 0
    try:  # display rotation of phone videos; decoding one frame is cheap
        for frame in c.decode(s):
            rotation = int(round(getattr(frame, "rotation", 0) or 0)) % 360
            break
    except av.error.FFmpegError:
        pass
    if rotation in (90, 270):
        w, h = h, w
    return VideoInfo(w, h, s.codec_context.name, fps, declared, duration, rotation)


def check_geometry(info: VideoInfo, name: str, out_w: int, out_h: int) -> CropPlan:
    """Landscape video whose width-resize fills the crop; otherwise an invalid_video error that says why."""
    if info.height > info.width:
        raise SourceError(
            "invalid_video",
            f"{name} is a portrait video ({info.width}x{info.height}); camless needs landscape driving video "
            f"that a {out_w}x{out_h} crop can cover; remove it from the list",
        )
    plan = plan_width_crop(info.width, info.height, out_w, out_h)
    if plan is None:
        raise SourceError(
            "invalid_video",
            f"{name} is too wide ({info.width}x{info.height}) to fill a {out_w}x{out_h} crop after "
            f"resizing to width {out_w}; use a --size with a wider aspect ratio or remove it",
        )
    return plan


def iter_subsampled(
    path: Path, fps: float, plan: CropPlan, stats: DecodeStats, rotation: int = 0, threads: int = 0
) -> Iterator[tuple[float, int, np.ndarray]]:
    """Decode all frames, keep the first frame at or after each 1/fps tick (by timestamp), resized and cropped.

    Yields (timestamp s, source frame index, BGR uint8 [h, w, 3]). Per-packet decode errors are counted and skipped.
    Only kept frames are converted and scaled (swscale, area filter) which is most of the cost after decoding.
    """
    with _open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"  # frame+slice threads: 1.6x on single-slice streams
        if threads:
            s.codec_context.thread_count = threads
        tb = s.time_base
        last_slot = -1
        index = -1
        t0 = None
        demux = c.demux(s)
        while True:
            try:
                packet = next(demux)
            except StopIteration:
                break
            except av.error.FFmpegError as e:  # damaged container data: stop here, truncation check decides
                stats.notes.append(f"demux stopped: {e.__class__.__name__}")
                break
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                stats.decode_errors += 1
                continue
            for frame in frames:
                index += 1
                stats.n_decoded += 1
                pts = frame.pts if frame.pts is not None else frame.dts
                t = float(pts * tb) if pts is not None and tb else index / (fps or 25.0)
                if t0 is None:
                    t0 = t
                slot = int(math.floor((t - t0) * fps + 1e-6)) if fps > 0 else index  # first frame at or after each tick
                if slot <= last_slot:
                    continue
                last_slot = slot
                img = frame.reformat(
                    width=plan.resized_w, height=plan.resized_h, format="bgr24", interpolation="AREA"
                ).to_ndarray()
                if rotation == 180:
                    img = img[::-1, ::-1]
                yield t, index, apply_plan(img, plan)


def check_truncation(info: VideoInfo, stats: DecodeStats, name: str) -> None:
    """Fewer decoded frames than the container declares (beyond a small tolerance) means the file was cut short."""
    if info.declared_frames and stats.n_decoded < 0.95 * info.declared_frames - 2:
        raise SourceError(
            "truncated",
            f"{name} ends after {stats.n_decoded} of {info.declared_frames} declared frames "
            f"(cut short or damaged); re-download it",
        )
    if stats.n_decoded == 0:
        raise SourceError(
            "invalid_video",
            f"{name}: no frame could be decoded ({stats.decode_errors} packet errors); the file is damaged",
        )


def prefetch(items: Iterator, depth: int = 16) -> Iterator:
    """Run a generator in a background thread (PyAV and OpenCV release the GIL), `depth` items ahead.

    Decoding overlaps with the per-frame work of the consumer; exceptions reach the consumer; stopping early
    stops the producer.
    """

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def produce() -> None:
        try:
            for x in items:
                while not stop.is_set():
                    try:
                        q.put(x, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(end)
        except BaseException as e:  # delivered to the consumer
            q.put(e)

    t = threading.Thread(target=produce, daemon=True, name="camless-decode")
    t.start()
    try:
        while True:
            x = q.get()
            if x is end:
                return
            if isinstance(x, BaseException):
                raise x
            yield x
    finally:
        stop.set()
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                pass
            t.join(timeout=0.05)
        if hasattr(items, "close"):
            items.close()
