"""Checkpoints: plain state dicts + config + counters, written atomically, loaded with weights_only=True."""

from __future__ import annotations

import random
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from camless_wild.errors import WeightsError
from camless_wild.io import atomic_output

FORMAT = "camless-checkpoint-1"
WEIGHTS_FORMAT = (
    "camless-weights-1"  # `camless export --format weights`: model weights, options and config, no training state
)


def rng_state() -> dict:
    st = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]), "python_pos": random.getstate()[2]}
    np_state = np.random.get_state()
    st["numpy"] = torch.from_numpy(np_state[1].astype(np.int64))
    st["numpy_pos"] = int(np_state[2])
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    # the tuples are the formats of random.getstate(), (version 3, 625 words, gauss_next), and of np.random.get_state(),
    # ("MT19937", 624 words, position, has_gauss, cached_gaussian); a cached normal deviate is not kept (has_gauss 0).
    # The words travel as int64 tensors so that the checkpoint loads with weights_only=True.
    random.setstate((3, tuple(st["python"]), st["python_pos"]))
    np.random.set_state(("MT19937", st["numpy"].numpy().astype(np.uint32), st["numpy_pos"], 0, 0.0))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def save(path: Path, payload: dict) -> Path:
    path = Path(path)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, **payload}, f)
    return path


def load(path: Path) -> dict:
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


def list_checkpoints(run: Path) -> list[Path]:
    d = Path(run) / "checkpoints"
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


def training_state(
    model: torch.nn.Module, optimizer, scheduler, scaler, step: int, epoch: int, nonfinite: int, config: dict
) -> dict:
    """Everything a resume needs to continue exactly: weights, optimizer/scheduler/scaler state, counters, config, RNG."""
    return {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict(),
        "step": step,
        "epoch": epoch,
        "nonfinite": nonfinite,
        "config": config,
        "model_options": asdict(model.options),
        "rng": rng_state(),
    }


def restore_training_state(ck: dict, path: Path, model: torch.nn.Module, optimizer, scheduler, scaler) -> None:
    """The inverse of training_state (the counters are the caller's to read)."""
    from camless_wild.errors import CamlessError

    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CamlessError(f"checkpoint {path} does not fit this model ({str(e).splitlines()[0]})") from None
    optimizer.load_state_dict(ck["optimizer"])
    scheduler.load_state_dict(ck["scheduler"])
    scaler.load_state_dict(ck["scaler"])
    set_rng_state(ck["rng"])
