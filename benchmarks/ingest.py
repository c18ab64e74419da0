"""Ingest throughput against the decode limit of the video.

    python benchmarks/ingest.py [--video PATH] [--min-frames 1000]

Loops a real 1280x720 H.264 clip (packets remuxed, no re-encode) to >= --min-frames frames, then prints source
frames/s for: pure PyAV decode with rgb24 conversion (the floor), decode of reference frames only (skip_frame NONREF,
a way to decode fewer frames), and `camless ingest` (download excluded: local files) with 1 and 2 workers.
Each row is the fastest of --repeats runs, taken in rounds (every row once a round). The floor is the faster of the
pure decodes with as many frame threads as cores and with one more.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import av

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parent.parent / "shared" / "data" / "videos" / "udacity_vehicle_detection_test_video.mp4"


def loop_video(src: Path, dst: Path, min_frames: int) -> int:
    """Concatenate the packets of src until >= min_frames frames, shifting timestamps; returns the frame count."""
    with av.open(str(src)) as inp:
        s = inp.streams.video[0]
        packets = [p for p in inp.demux(s) if p.size]
        n_src = len(packets)
        dur = (
            max(p.pts for p in packets)
            - min(p.pts for p in packets)
            + (packets[1].pts - packets[0].pts if n_src > 1 else 1)
        )
        dur = int(round(float(s.frames and (s.duration or 0)) or dur))
        loops = -(-min_frames // n_src)
        with av.open(str(dst), "w") as out:
            o = out.add_stream_from_template(s)
            for k in range(loops):
                for p in packets:
                    q = av.Packet(bytes(p))
                    q.pts, q.dts = p.pts + k * dur, p.dts + k * dur
                    q.time_base = p.time_base
                    q.is_keyframe = p.is_keyframe
                    q.stream = o
                    out.mux(q)
    return loops * n_src


def pure_decode(path: Path, threads: int, skip_nonref: bool = False) -> tuple[int, float]:
    t0 = time.perf_counter()
    n = 0
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        s.codec_context.thread_count = threads
        if skip_nonref:
            s.codec_context.skip_frame = "NONREF"
        for f in c.decode(s):
            f.to_ndarray(format="rgb24")
            n += 1
    return n, time.perf_counter() - t0


def run_ingest(
    paths: list[Path], out: Path, workers: int, threads: int, prefetch: bool = True, calibrate: bool = False
) -> tuple[int, float]:
    from camless_wild.data.ingest import IngestOptions, ingest
    from camless_wild.data.sources import expand_sources

    srcs = expand_sources([str(p) for p in paths])
    t0 = time.perf_counter()
    rows, _ = ingest(
        srcs,
        out,
        IngestOptions(decode_threads=threads, prefetch=prefetch, calibrate=calibrate),
        workers=workers,
        force=True,
    )  # 0 = auto
    dt = time.perf_counter() - t0
    assert all(r.status == "ok" for r in rows), [(r.status, r.error) for r in rows]
    if calibrate:
        return sum(r.n_decoded for r in rows), dt, rows
    return sum(r.n_decoded for r in rows), dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path, default=DEFAULT)
    ap.add_argument("--min-frames", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    tmp = Path(tempfile.mkdtemp(prefix="camless-bench-"))
    try:
        clip = tmp / "loop.mp4"
        n = loop_video(a.video, clip, a.min_frames)
        clip2 = tmp / "loop2.mp4"
        shutil.copy(clip, clip2)
        with av.open(str(clip)) as c:
            s = c.streams.video[0]
            desc = f"{s.codec_context.name} {s.width}x{s.height} {float(s.average_rate):g} fps, {n} frames"
        cores = os.cpu_count() or 1
        jobs = [
            (f"pure decode + rgb24 ({cores} thread{'s' * (cores > 1)})", 1, lambda: pure_decode(clip, cores)),
            (f"pure decode + rgb24 ({cores + 1} threads)", 1, lambda: pure_decode(clip, cores + 1)),
            ("pure decode + rgb24 (1 thread)", 1, lambda: pure_decode(clip, 1)),
            (f"decode reference frames only (NONREF, {cores} threads)", 1, lambda: pure_decode(clip, cores, True)),
            (
                f"camless ingest, 1 worker (auto: {cores + 1} decoder threads + prefetch thread)",
                1,
                lambda: run_ingest([clip], tmp / "o1", 1, 0),
            ),
            (
                "camless ingest, 1 worker confined to 1 thread (1 decoder thread, no prefetch)",
                1,
                lambda: run_ingest([clip], tmp / "o1s", 1, 1, prefetch=False),
            ),
            (
                f"camless ingest, 2 workers, 2 sources (auto: {max(1, cores // 2)} decoder thread each)",
                2,
                lambda: run_ingest([clip, clip2], tmp / "o2", 2, 0),
            ),
        ]
        # rounds, each row once a round, so that the floor and the ingest rows see the same spells of a shared machine
        from speed import Reading

        speed = Reading()
        runs: list[list[tuple[int, float]]] = [[] for _ in jobs]
        for _ in range(a.repeats):
            for i, (_, _, fn) in enumerate(jobs):
                runs[i].append(fn())
        rows = [(name, w, *min(r, key=lambda x: x[1])) for (name, w, _), r in zip(jobs, runs)]
        floor = max(rows[0][2] / rows[0][3], rows[1][2] / rows[1][3])  # the faster of cores and cores + 1 threads
        floor1 = rows[2][2] / rows[2][3]
        t = Table(
            title=f"ingest throughput: {a.video.name} looped ({desc}), 10 fps sampling, 640x192, "
            f"{cores} cores {platform.machine()}"
        )
        for col in (
            "what",
            "workers",
            "frames decoded",
            "seconds",
            "ref. s",
            "source frames/s",
            "x floor (best threads)",
            "x floor (1 thread)",
        ):
            t.add_column(col)
        for name, w, k, dt in rows:
            fps = k / dt
            t.add_row(
                name,
                str(w),
                str(k),
                f"{dt:.2f}",
                f"{speed.ref(dt):.2f}",
                f"{fps:.0f}",
                f"{fps / floor:.2f}",
                f"{fps / floor1:.2f}",
            )
        t.title += f"; {speed.title()}"
        Console(width=200).print(t)
        # the default ingest also self-calibrates each video from its stored frames (once, after the shard is written)
        k, dt, done = run_ingest([clip], tmp / "oc", 1, 0, calibrate=True)
        calib = sum(r.calib_seconds for r in done)
        c = Table(title="the same ingest with self-calibration (the default), 1 worker, once")
        for col in ("frames decoded", "seconds in all", "decode and filter", "calibration", "camera", "reason"):
            c.add_column(col)
        from camless_wild.data.shards import read_attrs

        r0 = done[0]
        reason = read_attrs(tmp / "oc" / r0.shard)["video_camera"]["reason"][:70]
        c.add_row(str(k), f"{dt:.2f}", f"{dt - calib:.2f}", f"{calib:.2f}", r0.calib_status, reason)
        Console(width=200).print(c)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
