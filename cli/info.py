"""`camless info`: what this installation can do (versions, devices, encoders, whether the CPU speed tricks hold)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from camless_cli.console import emit, json_option
from camless_wild import __version__
from camless_wild.camera import sfm
from camless_wild.speedups import status

commands = typer.Typer()  # registered by camless_cli.app


@commands.command()
def info(
    json_path: Optional[Path] = json_option("the same facts"),
) -> None:
    """Show versions of camless and its engines, the compute devices and the available encoders.

    Example: camless info
    """
    import av  # lazy: spares importing av
    import cv2  # lazy: spares importing cv2
    import h5py  # lazy: spares importing h5py
    import torch  # lazy: spares importing torch
    import torchvision  # lazy: spares importing torchvision
    import yt_dlp  # lazy: spares importing yt_dlp

    from camless_wild.networks.encoders import ENCODERS  # lazy: spares importing torch

    facts = {
        "camless": __version__,
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "pyav": av.__version__,
        "libavcodec": ".".join(map(str, av.library_versions["libavcodec"])),
        "opencv": cv2.__version__,
        "h5py": h5py.__version__,
        "yt_dlp": yt_dlp.version.__version__,
        "pycolmap": sfm.version(),  # None when missing or broken (self-calibration then refuses, naming it)
        "cuda_devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        if torch.cuda.is_available()
        else [],
        "cpu_threads": torch.get_num_threads(),
        "encoders": list(ENCODERS),
        "speedups": status(),
    }
    t = Table(title="camless installation", show_header=False)
    t.add_row("camless", __version__)
    t.add_row("torch / torchvision", f"{facts['torch']} / {facts['torchvision']}")
    t.add_row("PyAV / FFmpeg", f"{facts['pyav']} / {facts['libavcodec']} (libavcodec)")
    t.add_row("OpenCV / h5py / yt-dlp", f"{facts['opencv']} / {facts['h5py']} / {facts['yt_dlp']}")
    t.add_row("pycolmap (self-calibration)", facts["pycolmap"] or "missing or broken: pip install pycolmap")
    cuda = facts["cuda_devices"]
    t.add_row("CUDA devices", f"{len(cuda)} x {cuda[0]}" if cuda else "none")
    t.add_row("CPU threads", str(facts["cpu_threads"]))
    t.add_row("encoders", ", ".join(ENCODERS))
    s = Table(title="CPU speed tricks on this torch (camless_wild/speedups.py)")
    for col in ("trick", "where", "holds", "off"):
        s.add_column(col)
    for row in facts["speedups"]:
        s.add_row(row["name"], row["where"], "yes" if row["holds"] else f"NO: {row['problem']}", row["off"])
    emit(facts, json_path, [t, s])
