"""What a training checkpoint holds: plain state dicts + config + counters + RNG states, so that a resume continues
exactly (the files themselves are run_folder.py's: written atomically, loaded with weights_only=True)."""

from __future__ import annotations

import random
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from camless_wild.errors import CamlessError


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

    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CamlessError(f"checkpoint {path} does not fit this model ({str(e).splitlines()[0]})") from None
    optimizer.load_state_dict(ck["optimizer"])
    scheduler.load_state_dict(ck["scheduler"])
    scaler.load_state_dict(ck["scaler"])
    set_rng_state(ck["rng"])
