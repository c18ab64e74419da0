"""Render, ingest, train and evaluate on the synthetic world: the one path the demo, the benchmarks and the tests share."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from camless_wild.config import TrainConfig, configure
from camless_wild.data.shards import ShardReader, list_shards
from camless_wild.errors import DataError
from camless_wild.run_folder import latest
from camless_wild.world.synth import SynthConfig, write_synthetic

TRAIN, VAL = "synthetic", "held_out"  # the dataset names a world's runs and evaluations use


@dataclass(frozen=True)
class World:
    train: Path  # a dataset folder (shards/, manifest.csv)
    val: Path
    truth: tuple[float, float, float, float]  # normalised K of the camera that rendered both
    constant_abs_rel: float  # the best constant depth (median scaled) on the held-out frames


def best_constant(gts: list[np.ndarray]) -> float:
    """abs_rel of a constant depth under per-image median scaling (1e-3 < gt < 80, no crop)."""
    from camless_wild.eval.depth import evaluate_depth  # lazy: spares importing cv2

    return evaluate_depth(gts, [np.ones_like(g) for g in gts], garg_crop=False)["abs_rel"]


def make_world(
    out: Path,
    train: SynthConfig,
    val: SynthConfig,
    size: tuple[int, int] | None = None,
    calibrate: bool = False,
    workers: int | None = None,
) -> World:
    """Render both streets (`workers` processes) and ingest them through `camless ingest` at `size` (default: the render
    size), with or without the self-calibration of the training street's camera; cached in out."""
    from camless_wild.data.ingest import IngestOptions, ingest  # lazy: spares importing av, cv2
    from camless_wild.data.sources import expand_sources  # lazy: spares importing av, cv2

    out = Path(out)
    w, h = size or (train.width, train.height)
    for name, cfg in (("train", train), ("val", val)):
        data = out / "data" / name
        if (data / "stats.json").exists():
            continue
        write_synthetic(out / "videos" / name, cfg, "street", workers=workers)
        # the held-out street is only evaluated: its camera is never needed
        opts = IngestOptions(width=w, height=h, calibrate=calibrate and name == "train")
        rows, _ = ingest(expand_sources([str(out / "videos" / name)]), data, opts)
        bad = [r for r in rows if r.status != "ok"]
        if bad:
            raise DataError(f"ingest of the synthetic {name} street failed: {bad[0].status}: {bad[0].error}")
    with ShardReader(list_shards(out / "data" / "val")[0]) as r:
        constant = best_constant(list(r.array("depth")))
        truth = r.intrinsics
    return World(out / "data" / "train", out / "data" / "val", truth, constant)


def train_config(world: World, **options) -> TrainConfig:
    """A TrainConfig on the world's streets (held-out validation every 100 steps); options set any option by its name
    (a TrainConfig field, or a model / loss field: encoder=..., camera="net", automask=...)."""
    base = dict(
        data=[f"{TRAIN}={world.train}"],
        mix=TRAIN,
        val_data=[f"{VAL}={world.val}"],
        pretrained="none",
        lr_step_epochs=10**9,
        save_every=10**9,
        image_every=0,
        log_every=10,
        val_every=100,
    )
    return configure(**{**base, **options})


def train(
    cfg: TrainConfig, run: Path, device: str | None = None, on_event: Callable[[str, dict], None] | None = None
) -> tuple[list[dict], int]:
    """Train (resuming a run left in `run`); the run's metrics records and the step it ended at."""
    from camless_wild.train.trainer import Trainer  # lazy: spares importing cv2, torch

    run = Path(run)
    trainer = Trainer(cfg, run, resume=latest(run) is not None, device=device, on_event=on_event)
    trainer.fit()
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()], trainer.step


def camera(
    seed: int,
    fx_norm: float = SynthConfig.fx_norm,
    cx_norm: float = SynthConfig.cx_norm,
    cy_norm: float = SynthConfig.cy_norm,
    **kw,
) -> SynthConfig:
    """A street of `seed` seen by a camera with these normalised intrinsics (square pixels)."""
    return replace(SynthConfig(), seed=seed, fx_norm=fx_norm, cx_norm=cx_norm, cy_norm=cy_norm, **kw)
