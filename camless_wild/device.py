"""The compute device a command runs on: one check for every --device (cpu, cuda, cuda:N, mps; none: cuda when present)."""

from __future__ import annotations

import re

import torch

from camless_wild.errors import ConfigError

DEVICES = "cpu, cuda, cuda:N, mps"


def resolve_device(name: str | None) -> torch.device:
    """--device -> a torch.device this machine has; ConfigError saying what is available otherwise."""
    if name is None or name == "":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    text = str(name).strip().lower()
    if not re.fullmatch(r"cpu|mps|cuda(:\d+)?", text):
        raise ConfigError(f"--device must be one of {DEVICES}, not '{name}'")
    if text.startswith("cuda"):
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(text.split(":")[1]) if ":" in text else 0
        if n == 0:
            raise ConfigError(f"--device {name}: this machine has no CUDA GPU that torch can use; use --device cpu")
        if index >= n:
            raise ConfigError(f"--device {name}: this machine has {n} CUDA GPU(s) (cuda:0..cuda:{n - 1})")
    if text == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ConfigError(f"--device {name}: Apple's MPS backend is not available here; use --device cpu")
    return torch.device(text)


def autocast_dtype(device: torch.device) -> torch.dtype:
    """The mixed-precision type of --amp on a device: bfloat16 where it runs natively (CPU, recent CUDA GPUs), else
    float16 (older CUDA GPUs; it needs a GradScaler)."""
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return torch.float16
    return torch.bfloat16
