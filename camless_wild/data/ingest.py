"""Ingest: sources -> static-filtered, resized and cropped frames -> one HDF5 shard per source + manifest.

`process_source` is the per-source task; it runs in a worker process (local pool) or on a Dask worker and
returns a manifest row. The parent alone writes manifest.csv and stats.json.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

from camless_wild.data.download import DownloadOptions, download
from camless_wild.data.frames import encode_jpeg
from camless_wild.data.manifest import ManifestRow, read_manifest, write_manifest, write_stats
from camless_wild.data.motion import MotionFilter, MotionOptions
from camless_wild.data.shards import ShardWriter, read_attrs, validate_shard
from camless_wild.data.sources import Source
from camless_wild.data.video import DecodeStats, check_geometry, check_truncation, iter_subsampled, prefetch, probe
from camless_wild.errors import SourceError

SHARD_DIR = "shards"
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

    def describe(self) -> dict:
        d = asdict(self)
        d["download"].pop("cookies", None)  # a path to secrets does not belong in stats
        return d


def shard_path(out: Path, uid: str) -> Path:
    return out / SHARD_DIR / f"{uid}.h5"


def _segment_flush(writer: ShardWriter, seg: dict, min_len: int) -> int:
    if len(seg["jpeg"]) >= min_len:
        writer.add_segment(seg["jpeg"], seg["t"], seg["idx"], seg["motion"])
        n = len(seg["jpeg"])
    else:
        n = 0
    for v in seg.values():
        v.clear()
    return n


def sidecar_attrs(video: Path, plan) -> dict:
    """Hook for sources with ground truth next to the video (the synthetic world); none for plain videos."""
    from camless_wild.data import sidecar

    return sidecar.attrs_for(video, plan)


def sidecar_datasets(video: Path, plan, source_index) -> dict:
    from camless_wild.data import sidecar

    return sidecar.datasets_for(video, plan, source_index)


def process_source(src: Source, out: str | Path, options: IngestOptions, on_frames: Callable[[int], None] | None = None) -> ManifestRow:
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
            "source": src.source, "uid": src.uid, "kind": "wild", "fps": options.fps, "source_fps": info.fps,
            "source_size": [info.width, info.height], "crop": list(plan.crop), "resize_scale": plan.scale[0],
            "resized_size": [plan.resized_w, plan.resized_h], "codec": info.codec, **options.motion.as_attrs(),
        }
        attrs.update(sidecar_attrs(path, plan))
        stats = DecodeStats()
        mf = MotionFilter(options.motion)
        writer = ShardWriter(shard_path(out, src.uid), attrs)
        seg: dict[str, list] = {"jpeg": [], "t": [], "idx": [], "motion": []}
        n_candidates = n_static = kept = 0
        last_report = errors_seen = 0
        frames = iter_subsampled(path, options.fps, plan, stats, info.rotation, options.decode_threads)
        if options.prefetch:
            frames = prefetch(frames)
        for t, idx, img in frames:
            n_candidates += 1
            if stats.decode_errors != errors_seen:  # frames were lost: no temporal neighbour across the hole
                errors_seen = stats.decode_errors
                mf.reset()
            d = mf.update(img, t)
            if d.new_segment:
                kept += _segment_flush(writer, seg, options.motion.min_segment)
            if d.keep:
                seg["jpeg"].append(encode_jpeg(img))
                seg["t"].append(t)
                seg["idx"].append(idx)
                seg["motion"].append(d.motion)
            elif d.reason == "static":
                n_static += 1
            if on_frames and stats.n_decoded - last_report >= 50:
                on_frames(stats.n_decoded - last_report)
                last_report = stats.n_decoded
        kept += _segment_flush(writer, seg, options.motion.min_segment)
        if on_frames:
            on_frames(stats.n_decoded - last_report)
        row.n_decoded = stats.n_decoded
        check_truncation(info, stats, name)
        if n_candidates < options.motion.min_segment:
            raise SourceError("too_short", f"{name} gives only {n_candidates} frames at {options.fps:g} fps "
                                           f"(need {options.motion.min_segment}); use longer clips")
        if kept == 0:
            if n_static >= 0.5 * n_candidates:
                raise SourceError("too_static", f"{name}: {n_static} of {n_candidates} frames move less than "
                                                f"{options.motion.min_motion:g} px; no moving segment of >= {options.motion.min_segment} frames")
            raise SourceError("too_short", f"{name}: no segment of >= {options.motion.min_segment} moving frames "
                                           f"between scene cuts ({n_candidates} frames at {options.fps:g} fps)")
        row.n_kept, row.n_segments = kept, writer.segments
        row.seconds = time.time() - t0
        notes = []
        if stats.decode_errors:
            notes.append(f"{stats.decode_errors} damaged packets skipped")
        notes += stats.notes
        row.error = "; ".join(notes)
        extra = sidecar_datasets(path, plan, writer.d["source_index"][:]) if attrs.get("kind") == "synthetic" else {}
        for key, value in extra.items():
            writer.add_dataset(key, value)
        writer.commit({"n_decoded": stats.n_decoded, "n_candidates": n_candidates, "n_static": n_static,
                       "decode_errors": stats.decode_errors, "seconds": row.seconds, "note": row.error})
        writer = None
        row.shard = str(Path(SHARD_DIR) / f"{src.uid}.h5")
    except SourceError as e:
        row.status, row.error = e.status, " ".join(str(e).split())
    except Exception as e:  # a bug or an unexpected library failure costs only this source
        tb = traceback.extract_tb(e.__traceback__)[-1]
        row.status = "invalid_video"
        row.error = f"unexpected {type(e).__name__}: {str(e)[:200]} (at {Path(tb.filename).name}:{tb.lineno}); please report it"
    finally:
        if writer is not None:
            writer.abort()
        if downloaded is not None and not options.keep_raw and row.status in ("ok", "invalid_video", "truncated", "too_static", "too_short"):
            downloaded.unlink(missing_ok=True)
    if row.status != "ok":
        row.n_kept = row.n_segments = 0
        row.shard = ""
    row.seconds = time.time() - t0
    return row


def row_from_shard(src: Source, out: Path) -> ManifestRow | None:
    """Rebuild the manifest row of a finished shard (a run killed between the shard's rename and its row)."""
    p = shard_path(out, src.uid)
    if not p.exists() or not validate_shard(p):
        return None
    a = read_attrs(p)
    if a.get("uid") != src.uid:
        return None
    return ManifestRow(uid=src.uid, source=src.source, status="ok", error=a.get("note", "") or "", attempts=1,
                       n_decoded=int(a.get("n_decoded", 0)), n_kept=int(a["n_frames"]), n_segments=int(a["n_segments"]),
                       shard=str(Path(SHARD_DIR) / p.name), seconds=float(a.get("seconds", 0.0)))


@dataclass
class Plan:
    todo: list[Source]
    done: dict[str, ManifestRow]  # uid -> row kept as it is
    skipped_ok: int = 0
    skipped_failed: int = 0
    adopted: int = 0


def plan_work(sources: list[Source], out: Path, retry_failed: bool, force: bool) -> Plan:
    """Resume: ok rows with a valid shard are kept, failed rows too unless retry_failed; force redoes everything."""
    old = read_manifest(out / "manifest.csv")
    plan = Plan(todo=[], done={})
    for uid, row in old.items():  # rows of sources not in this run stay in the manifest
        plan.done[uid] = row
    for s in sources:
        row = old.get(s.uid)
        if force:
            plan.done.pop(s.uid, None)
            plan.todo.append(s)
            continue
        if row is not None and row.status == "ok" and validate_shard(out / row.shard, row.n_kept):
            plan.skipped_ok += 1
            continue
        if row is not None and row.status != "ok" and not retry_failed:
            plan.skipped_failed += 1
            continue
        adopted = row_from_shard(s, out)
        if adopted is not None:
            if row is not None:
                adopted.attempts = row.attempts
            plan.done[s.uid] = adopted
            plan.adopted += 1
            continue
        plan.done.pop(s.uid, None)
        plan.todo.append(s)
    return plan


def clean_temporaries(out: Path) -> int:
    """Remove shard temp files and partial downloads left by a killed run."""
    n = 0
    for pattern in (f"{SHARD_DIR}/*.h5.tmp", f"{RAW_DIR}/*.part", f"{RAW_DIR}/*.ytdl", "*.tmp"):
        for p in out.glob(pattern):
            p.unlink(missing_ok=True)
            n += 1
    return n


class Recorder:
    """Keeps the manifest on disk in source order after every finished source."""

    def __init__(self, out: Path, sources: list[Source], plan: Plan):
        self.out = out
        self.order = [s.uid for s in sources]
        self.rows = dict(plan.done)
        self.previous = read_manifest(out / "manifest.csv")

    def record(self, row: ManifestRow) -> None:
        prev = self.previous.get(row.uid)
        if prev is not None:
            row = replace(row, attempts=prev.attempts + 1)
        self.rows[row.uid] = row
        self.flush()

    def ordered(self) -> list[ManifestRow]:
        first = [self.rows[u] for u in self.order if u in self.rows]
        rest = [r for u, r in self.rows.items() if u not in set(self.order)]
        return first + rest

    def flush(self) -> None:
        write_manifest(self.out / "manifest.csv", self.ordered())


def run_local(todo: list[Source], out: Path, options: IngestOptions, workers: int,
              on_done: Callable[[ManifestRow], None], on_frames: Callable[[int], None]) -> None:
    """Supervised pool of spawned worker processes: a crashed worker costs only the source it held."""
    if workers <= 1:
        for s in todo:
            on_done(process_source(s, out, options, on_frames))
        return
    import multiprocessing as mp
    import queue

    from camless_wild.data import pool

    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    pending = list(reversed(todo))
    slots: dict[int, tuple] = {}  # worker id -> (process, its task queue, the source it holds or None)

    def start(w: int) -> None:
        tq = ctx.Queue()
        p = ctx.Process(target=pool.worker, args=(w, tq, results, str(out), options), daemon=True)
        p.start()
        slots[w] = (p, tq, None)

    def assign(w: int) -> None:
        p, tq, _ = slots[w]
        if pending:
            s = pending.pop()
            tq.put(s)
            slots[w] = (p, tq, s)
        else:
            tq.put(None)
            slots[w] = (p, tq, None)

    def handle(msg) -> None:
        kind, w, payload = msg
        if kind == "frames":
            on_frames(payload)
        elif kind == "done":
            on_done(payload)
            assign(w)

    for w in range(min(workers, len(todo))):
        start(w)
        assign(w)
    try:
        while any(s is not None for _, _, s in slots.values()):
            try:
                handle(results.get(timeout=0.5))
            except queue.Empty:
                pass
            for w, (p, tq, s) in list(slots.items()):
                if s is None or p.is_alive():
                    continue
                while True:  # messages it sent before dying come first
                    try:
                        handle(results.get_nowait())
                    except queue.Empty:
                        break
                if slots[w][2] is s:
                    on_done(ManifestRow(uid=s.uid, source=s.source, status="invalid_video", attempts=1,
                                        error=f"the worker crashed (exit code {p.exitcode}) on this source; the file is probably damaged"))
                    start(w)
                    assign(w)
    finally:
        for p, tq, _ in slots.values():
            if p.is_alive():
                p.terminate()
        for p, _, _ in slots.values():
            p.join(timeout=5)


def run_dask(todo: list[Source], out: Path, options: IngestOptions, workers: int, scheduler: str | None,
             on_done: Callable[[ManifestRow], None]) -> None:
    """The same per-source task on a Dask cluster (a local one on loopback when no scheduler is given)."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        from camless_wild.errors import ConfigError

        raise ConfigError("--executor dask needs the dask extra: pip install 'camless-wild[dask]'") from None
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    try:
        futures = {client.submit(process_source, s, str(out), options, key=f"ingest-{s.uid}", pure=False): s for s in todo}
        for fut in as_completed(futures):
            s = futures[fut]
            try:
                row = fut.result()
            except Exception as e:  # the worker died
                row = ManifestRow(uid=s.uid, source=s.source, status="invalid_video", attempts=1,
                                  error=f"the Dask task failed ({type(e).__name__}: {str(e)[:150]})")
            on_done(row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def ingest(sources: list[Source], out: Path, options: IngestOptions = IngestOptions(), workers: int = 1,
           executor: str = "local", scheduler: str | None = None, retry_failed: bool = False, force: bool = False,
           on_plan: Callable[[Plan], None] | None = None, on_done: Callable[[ManifestRow], None] | None = None,
           on_frames: Callable[[int], None] | None = None) -> tuple[list[ManifestRow], dict]:
    """Run (or resume) an ingest into `out`. Returns the manifest rows of this run's sources and the stats."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    clean_temporaries(out)
    plan = plan_work(sources, out, retry_failed, force)
    if on_plan:
        on_plan(plan)
    rec = Recorder(out, sources, plan)
    rec.flush()

    def done(row: ManifestRow) -> None:
        rec.record(row)
        if on_done:
            on_done(row)

    frames = on_frames or (lambda n: None)
    if options.decode_threads == 0 and executor == "local":
        busy = max(1, min(workers, len(plan.todo) or 1))
        cores = os.cpu_count() or 1
        options = replace(options, decode_threads=max(1, cores // busy), prefetch=options.prefetch and busy < cores)
    if plan.todo:
        if executor == "dask":
            run_dask(plan.todo, out, options, workers, scheduler, done)
        elif executor == "local":
            run_local(plan.todo, out, options, workers, done, frames)
        else:
            from camless_wild.errors import ConfigError

            raise ConfigError(f"--executor must be local or dask, not '{executor}'")
    rows = rec.ordered()
    stats = write_stats(out / "stats.json", rows, options.describe(), time.time() - t0)
    wanted = {s.uid for s in sources}
    return [r for r in rows if r.uid in wanted], stats


def iter_shards(out: Path) -> Iterable[Path]:
    return sorted((out / SHARD_DIR).glob("*.h5"))
