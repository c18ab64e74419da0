"""`camless ingest`: videos from the internet or disk -> static-filtered HDF5 shards."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from camless_cli.choices import Executor, OnOff
from camless_cli.console import check_out_folder, json_option, json_to_stdout, write_result

commands = typer.Typer()  # registered by camless_cli.app

EXAMPLE = """
Examples:

  camless ingest urls.txt --out data/wild

  camless ingest clips/ https://example.com/drive.mp4 --out data/wild --workers 4

  camless ingest urls.csv --out data/wild --executor dask --scheduler tcp://10.0.0.5:8786
"""


@commands.command(epilog=EXAMPLE)
def ingest(
    sources: list[str] = typer.Argument(
        ...,
        help="URL lists (.txt one per line), URL tables (.csv, .tsv, .parquet with a url column), URLs, video files or folders.",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Dataset folder: shards/, manifest.csv, stats.json.", callback=check_out_folder
    ),
    fps: float = typer.Option(10.0, help="Frames per second to sample, by timestamp."),
    size: str = typer.Option("640x192", help="Stored frame size WxH (resize to the width, centre crop)."),
    min_motion: float = typer.Option(
        1.0, help="Keep a frame when the median flow from the last kept one reaches this (px at --size)."
    ),
    workers: int = typer.Option(1, min=1, help="Parallel worker processes (or Dask workers of a local cluster)."),
    executor: Executor = typer.Option(Executor.local, help="local (process pool) or dask."),
    scheduler: Optional[str] = typer.Option(
        None, help="Dask scheduler address, e.g. tcp://HOST:8786; without it a local cluster."
    ),
    retry_failed: bool = typer.Option(
        False, "--retry-failed", help="Process sources that failed in an earlier run again."
    ),
    force: bool = typer.Option(False, "--force", help="Redo every source, even finished ones."),
    cookies: Optional[Path] = typer.Option(None, help="Netscape cookies file for yt-dlp (sites with bot checks)."),
    max_height: int = typer.Option(720, help="Download the best single-file video up to this height."),
    keep_raw: bool = typer.Option(False, "--keep-raw/--delete-raw", help="Keep downloaded videos in OUT/raw/."),
    sleep: float = typer.Option(0.0, help="Polite pause (s) between requests to a site."),
    rate_limit: Optional[str] = typer.Option(None, help="Download rate limit, e.g. 2M (bytes/s)."),
    url_col: str = typer.Option(
        "url", help="The URL column of .csv / .tsv / .parquet tables; the other columns go into manifest.csv."
    ),
    strict: bool = typer.Option(
        False, "--strict", help="Exit non-zero when any source failed (default: only when none ended ok)."
    ),
    calibrate: OnOff = typer.Option(
        OnOff.on,
        help="Self-calibrate each video's camera from its stored frames (structure from motion on the windows that "
        "turn; ~10-30 s a video); off skips it (a rerun with on calibrates the shards without decoding again).",
    ),
    json_path: Optional[Path] = json_option("the summary"),
) -> None:
    """Download and ingest videos: decode, subsample, resize+crop, drop static frames, write one HDF5 shard per source.

    Resumable: rerunning the same command skips finished sources. Failed sources get a status and a one-line reason in
    OUT/manifest.csv. Exit status 1 when no source ended ok (with --strict: when any failed), so `ingest && train` stops.
    """

    from camless_wild.data.download import DownloadOptions  # lazy: spares importing av, cv2
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2
    from camless_wild.data.ingest import IngestOptions  # lazy: spares importing av, cv2, h5py
    from camless_wild.data.ingest import ingest as run  # lazy: spares importing av, cv2, h5py
    from camless_wild.data.motion import MotionOptions  # lazy: spares importing cv2
    from camless_wild.data.sources import expand_sources  # lazy: spares importing av, cv2

    w, h = parse_size(size)
    options = IngestOptions(
        fps=fps,
        width=w,
        height=h,
        motion=replace(MotionOptions(), min_motion=min_motion),
        download=DownloadOptions(
            max_height=max_height, cookies=str(cookies) if cookies else None, sleep_s=sleep, rate_limit=rate_limit
        ),
        keep_raw=keep_raw,
        calibrate=calibrate is OnOff.on,
    ).validate()
    srcs = expand_sources(sources, url_col)
    console = Console(stderr=True)
    state = {"frames": 0, "t0": time.time()}
    progress = Progress(
        TextColumn("[bold]ingest"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("sources"),
        TextColumn("{task.fields[fps]:>7.1f} frames/s"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )
    task = progress.add_task("ingest", total=0, fps=0.0)

    def on_resume(work) -> None:
        progress.update(task, total=len(work.todo))
        skipped = work.skipped_ok + work.skipped_failed + work.adopted
        if skipped:
            console.print(
                f"resuming: {work.skipped_ok + work.adopted} sources already done, {work.skipped_failed} failed earlier "
                f"(--retry-failed to redo them), {len(work.todo)} to process"
            )

    def on_frames(n: int) -> None:
        state["frames"] += n
        progress.update(task, fps=state["frames"] / max(1e-6, time.time() - state["t0"]))

    def on_done(row) -> None:
        progress.advance(task)
        if row.status != "ok":
            progress.console.print(
                f"[yellow]{row.status}[/] {escape(row.source)}: {escape(row.error)}", highlight=False, soft_wrap=True
            )

    with progress:
        rows, stats = run(
            srcs,
            out,
            options,
            workers=workers,
            executor=executor.value,
            scheduler=scheduler,
            retry_failed=retry_failed,
            force=force,
            on_resume=on_resume,
            on_done=on_done,
            on_frames=on_frames,
        )
    failed = [r for r in rows if r.status != "ok"]
    if json_path is not None:
        summary = {
            "out": str(out),
            "sources": len(rows),
            "ok": len(rows) - len(failed),
            "failed": len(failed),
            "by_status": stats["by_status"],
            "n_frames": stats["n_frames"],
            "cameras": {s: sum(r.calib_status == s for r in rows) for s in ("determined", "undetermined")},
            "manifest": str(out / "manifest.csv"),
        }
        write_result(summary, json_path)
    t = Table(title=f"ingest summary: {out}")
    for c in ("status", "sources", "frames kept", "segments"):
        t.add_column(c, justify="right" if c != "status" else "left")
    for status, n in stats["by_status"].items():
        if n:
            mine = [r for r in rows if r.status == status]
            t.add_row(status, str(n), str(sum(r.n_kept for r in mine)), str(sum(r.n_segments for r in mine)))
    report = console if json_to_stdout(json_path) else Console()  # stdout carries the JSON
    report.print(t)
    report.print(f"{stats['n_frames']} frames in {stats['by_status']['ok']} shards; manifest: {out / 'manifest.csv'}")
    calibrated = [r for r in rows if r.calib_status]
    if calibrated:
        det = [r for r in calibrated if r.calib_status == "determined"]
        report.print(
            f"cameras: {len(det)} of {len(calibrated)} videos determined"
            + (f" (f/W {', '.join(f'{r.f_norm:.3f}' for r in det[:8])}{' ...' if len(det) > 8 else ''})" if det else "")
            + "; the others train with the run's pooled focal length (manifest.csv: calib_status, f_norm)"
        )
    if rows and (len(failed) == len(rows) or (strict and failed)):
        console.print(
            f"[bold red]error:[/] {len(failed)} of {len(rows)} sources failed"
            + ("" if strict else " and none ended ok")
            + f"; see {escape(str(out / 'manifest.csv'))} for each reason",
            highlight=False,
            soft_wrap=True,
        )
        raise typer.Exit(1)
