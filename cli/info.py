"""`camless info`: what this installation can do (versions, devices, encoders)."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.table import Table

commands = typer.Typer()  # registered by camless_cli.app


@commands.command()
def info() -> None:
    """Show versions of camless and its engines, the compute devices and the available encoders.

    Example: camless info
    """
    import av
    import cv2
    import h5py
    import torch
    import torchvision
    import yt_dlp

    from camless_wild import __version__
    from camless_wild.networks.encoders import ENCODERS

    t = Table(title="camless installation", show_header=False)
    t.add_row("camless", __version__)
    t.add_row("torch / torchvision", f"{torch.__version__} / {torchvision.__version__}")
    t.add_row(
        "PyAV / FFmpeg", f"{av.__version__} / {'.'.join(map(str, av.library_versions['libavcodec']))} (libavcodec)"
    )
    t.add_row("OpenCV / h5py / yt-dlp", f"{cv2.__version__} / {h5py.__version__} / {yt_dlp.version.__version__}")
    cuda = f"{torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "none"
    t.add_row("CUDA devices", cuda)
    t.add_row("CPU threads", str(torch.get_num_threads()))
    t.add_row("encoders", ", ".join(ENCODERS))
    Console().print(t)
