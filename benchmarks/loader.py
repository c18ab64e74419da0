"""The shard loader alone: triplets/s through the Trainer's own DataLoader, against the step it has to keep fed.

    python benchmarks/loader.py [--size 640x192] [--batch 12] [--workers 0,1,2] [--batches 40] [--video PATH]

Ingests the real highway clip (../shared/data/videos; a rendered synthetic street where it is absent, or --video) at
the size, then iterates `train_loader` (spawned persistent workers, 4 batches in flight each, augmentation on) exactly
as `camless train` builds it, with no training: triplets/s and batches/s over --batches batches after the workers have
started (the first 4 batches per worker are not timed). A step of batch B is fed when batches/s >= 1 / step time.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
VIDEO = HERE.parent.parent / "shared" / "data" / "videos" / "udacity_lanelines_solidWhiteRight.mp4"


def source_video(path: Path | None, tmp: Path) -> Path:
    """The clip to ingest: --video, the shared highway clip, or a rendered street (frames the loader decodes alike)."""
    if path is not None:
        return path
    if VIDEO.is_file():
        return VIDEO
    from camless_wild.world.synth import SynthConfig, write_synthetic

    return write_synthetic(tmp / "street", SynthConfig(width=640, height=192, frames=240, seed=0))[0]


def ingested_clip(video: Path | None, width: int, height: int, prefix: str) -> tuple[Path, Path]:
    """(the wild dataset folder of the ingested clip, the clip) in a fresh temporary folder."""
    from camless_wild.data.ingest import IngestOptions, ingest
    from camless_wild.data.sources import expand_sources

    tmp = Path(tempfile.mkdtemp(prefix=prefix))  # the caller removes it; removed here when the ingest fails
    try:
        clip = source_video(video, tmp)
        rows, _ = ingest(
            expand_sources([str(clip)]), tmp / "wild", IngestOptions(width=width, height=height, calibrate=False)
        )
        if rows[0].status != "ok":  # e.g. too static at a small size: the static filter counts pixels of stored frames
            raise SystemExit(f"error: ingest of {clip} at {width}x{height}: {rows[0].status}: {rows[0].error}")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp / "wild", clip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--video", type=Path, default=None)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    wild, video = ingested_clip(a.video, w, h, "camless-loader-")
    try:
        return _table(a, w, h, wild, video)
    finally:
        shutil.rmtree(wild.parent, ignore_errors=True)


def _table(a, w: int, h: int, wild: Path, video: Path) -> int:
    """The loader timed with each number of workers on the ingested clip; the table printed."""
    import os
    import platform

    import torch
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    from camless_wild.config import configure
    from camless_wild.data.datasets import MixSampler, TripletDataset
    from camless_wild.train.data_feed import load_datasets, train_loader

    speed = Reading()
    t = Table(
        title=f"shard loader, {a.size}, batch {a.batch}, augmentation on, {video.name}, "
        f"{os.cpu_count()} CPUs, {platform.machine()}"
    )
    for c in ("workers", "batches timed", "s", "ref. s", "triplets/s", "batches/s", "shortest step it feeds (s)"):
        t.add_column(c)
    for workers in (int(v) for v in a.workers.split(",")):
        cfg = configure(data=[f"wild={wild}"], mix="wild", width=w, height=h, batch_size=a.batch)
        cfg.workers = workers
        cfg.epoch_length = a.batch * (a.batches + 4 * max(workers, 1))
        datasets, weights = load_datasets(cfg.data, cfg.mix)
        dataset = TripletDataset(datasets, w, h, augment_on=True)
        sampler = MixSampler([len(d) for d in datasets], weights, 0, cfg.epoch_length)
        it = iter(train_loader(dataset, sampler, cfg, torch.device("cpu")))
        for _ in range(4 * max(workers, 1)):  # workers started, their queues filled once
            next(it)
        t0 = time.perf_counter()
        n = 0
        for _ in it:
            n += 1
        s = time.perf_counter() - t0
        t.add_row(
            str(workers),
            str(n),
            f"{s:.2f}",
            f"{speed.ref(s):.2f}",
            f"{n * a.batch / s:.1f}",
            f"{n / s:.2f}",
            f"{s / n:.3f}",
        )
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
