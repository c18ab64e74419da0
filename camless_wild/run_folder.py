"""The run folder, one owner: what `camless train` writes there and everything else reads through.

    RUN/config.json      the TrainConfig (plus a "cameras" summary of what the run found)
    RUN/checkpoints/     step_XXXXXXXX.pt: training checkpoints (train/checkpoint.py says what they hold)
    RUN/cameras.json     --camera video | given: the K of every video the run trained on (video_cameras.RunCameras)
    RUN/metrics.jsonl, RUN/tb/, RUN/MODEL_CARD.md, RUN/evaluations.json: the log, TensorBoard, the card (their modules)

A weights file (`camless export --format weights`) stands in for a checkpoint wherever one is read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from camless_wild.camera.video_cameras import RunCameras
from camless_wild.config import TrainConfig, resolve
from camless_wild.errors import DataError, WeightsError
from camless_wild.io import atomic_output, write_text_atomic

CONFIG = "config.json"
CAMERAS = "cameras.json"
CHECKPOINTS = "checkpoints"
FORMAT = "camless-checkpoint-1"
WEIGHTS_FORMAT = (
    "camless-weights-1"  # `camless export --format weights`: model weights, options and config, no training state
)


def write_config(run: Path, config: dict) -> Path:
    p = Path(run) / CONFIG
    write_text_atomic(p, json.dumps(config, indent=2) + "\n")
    return p


def read_config(run: Path) -> TrainConfig:
    return TrainConfig.load(Path(run) / CONFIG)


def read_config_dict(run: Path) -> dict:
    """config.json as written: the TrainConfig's fields and the "cameras" summary."""
    return json.loads((Path(run) / CONFIG).read_text())


def resolve_config(run: Path, resume: bool, config: Path | None, flags: dict[str, Any]) -> TrainConfig:
    """The config of a `camless train` call into `run` (config.resolve): on --resume the run's own config.json is the
    base, or, where it went missing, the one its latest checkpoint carries."""
    own, last = None, latest(run) if resume and config is None else None
    if resume and config is None and (Path(run) / CONFIG).is_file():
        own = read_config(run)
    elif last is not None:
        own = TrainConfig.from_dict(load_checkpoint(last).get("config") or {}, f"the config in checkpoint {last}")
    return resolve(own, config, flags)


def save_cameras(run: Path, cameras: RunCameras) -> Path:
    p = Path(run) / CAMERAS
    write_text_atomic(p, json.dumps(cameras.to_dict(), indent=2) + "\n")
    return p


def load_cameras(run: Path) -> RunCameras | None:
    """The run's cameras, None for a run that has none (--camera net, or a run made before cameras.json)."""
    p = Path(run) / CAMERAS
    if not p.is_file():
        return None
    try:
        return RunCameras.from_dict(json.loads(p.read_text()))
    except (ValueError, KeyError, TypeError) as e:
        raise DataError(f"{p} is damaged ({e}); retrain, or restore it from a copy of the run") from None


def save_checkpoint(path: Path, payload: dict) -> Path:
    """Write a checkpoint atomically; OutputError when the disk refuses it (the run's earlier checkpoints are intact)."""
    import torch  # here: the CLI reads run folders without loading torch

    path = Path(path)
    resume = "rerun the same command with --resume: the run goes on from its last checkpoint"
    with atomic_output(path, then=resume) as tmp:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, **payload}, f)
    return path


def load_checkpoint(path: Path) -> dict:
    import torch  # lazy: spares importing torch

    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"checkpoint {p} does not exist")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(
            f"checkpoint {p} cannot be read ({type(e).__name__}); it is damaged or not a camless checkpoint: "
            f"use another one from the run's checkpoints/ folder"
        ) from None
    if not isinstance(ck, dict) or ck.get("format") not in (FORMAT, WEIGHTS_FORMAT) or "model" not in ck:
        raise WeightsError(f"{p} is not a camless checkpoint (made by camless train) or weights file (camless export)")
    return ck


def checkpoint_path(run: Path, step: int) -> Path:
    return Path(run) / CHECKPOINTS / f"step_{step:08d}.pt"


def list_checkpoints(run: Path) -> list[Path]:
    d = Path(run) / CHECKPOINTS
    return sorted(d.glob("step_*.pt"), key=lambda p: int(p.stem.split("_")[1])) if d.is_dir() else []


def latest(run: Path) -> Path | None:
    c = list_checkpoints(run)
    return c[-1] if c else None


def prune(run: Path, keep: int) -> None:
    for p in list_checkpoints(run)[:-keep] if keep > 0 else []:
        p.unlink(missing_ok=True)


def find_checkpoint(run_or_file: Path) -> Path:
    """A checkpoint file, or the latest checkpoint of a run folder."""
    p = Path(run_or_file)
    if p.is_file():
        return p
    if p.is_dir():
        c = latest(p)
        if c is None:
            raise WeightsError(
                f"run folder {p} has no checkpoints (checkpoints/step_*.pt); train first or pass a .pt file"
            )
        return c
    raise WeightsError(f"{p} is neither a checkpoint file nor a run folder")
