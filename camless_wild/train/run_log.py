"""A run's logs: metrics.jsonl (one JSON record per line) and TensorBoard scalars and images, written by the main process.

On resume the records logged after the checkpoint (by the run that was interrupted) are cut, so none is duplicated.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from camless_wild.io import write_text_atomic

TAGS = {
    "loss": "loss/total",
    "lr": "train/lr",
    "images_per_s": "train/images_per_s",
    "nonfinite_skipped": "train/nonfinite_skipped",
    "fx": "camera/fx_over_W",
    "fy": "camera/fy_over_H",
    "cx": "camera/cx_over_W",
    "cy": "camera/cy_over_H",
}


def tag(key: str) -> str:
    """metrics.jsonl keys -> grouped TensorBoard tags (loss/..., camera/..., depth/..., train/...)."""
    if key in TAGS:
        return TAGS[key]
    if key.startswith("val/"):
        return "depth/" + key[4:]
    if key.startswith("automask_"):
        return "loss/automask_fraction_" + key.split("_")[-1]
    return key


class RunLog:
    def __init__(self, run: Path, main: bool = True):
        self.path = Path(run) / "metrics.jsonl"
        self.tb_dir = Path(run) / "tb"
        self.main = main
        self.tb = None

    def truncate(self, step: int) -> None:
        """Keep only records up to `step` (and drop a half-written last line)."""
        if not self.main or not self.path.exists():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) <= step:
                    keep.append(line)
            except ValueError:
                continue

        write_text_atomic(self.path, "".join(x + "\n" for x in keep))

    def open(self, step: int, config: dict | None = None) -> None:
        """Start TensorBoard, purging events after `step` (the resumed run rewrites them); the config as text."""
        if self.main:
            from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard (~1 s), only in the main process

            self.tb = SummaryWriter(str(self.tb_dir), purge_step=step or None)
            if config is not None:
                self.tb.add_text("config", "```json\n" + json.dumps(config, indent=2) + "\n```", step)

    def hparams(self, config: dict, metrics: dict) -> None:
        """The run's main options beside its final numbers (TensorBoard's HPARAMS tab)."""
        if self.tb is None:
            return
        flat = {f"{k}": v for k, v in config.items() if isinstance(v, (int, float, str, bool))}
        flat.update(
            {f"model.{k}": v for k, v in config.get("model", {}).items() if isinstance(v, (int, float, str, bool))}
        )
        self.tb.add_hparams(
            flat,
            {f"hparam/{k}": v for k, v in metrics.items() if isinstance(v, (int, float))},
            run_name="hparams",
            global_step=metrics.get("step"),
        )

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None

    def write(self, record: dict) -> None:
        """One record to metrics.jsonl; its numbers (but step and epoch) to TensorBoard."""
        if not self.main:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(tag(k), v, record["step"])

    def images(self, step: int, color: torch.Tensor, disp: torch.Tensor, uncertainty: torch.Tensor | None) -> None:
        """The first sample's input [3, H, W], disparity and uncertainty [1, h, w] as TensorBoard images."""
        if self.tb is None:
            return
        from camless_wild import viz  # lazy: spares importing cv2

        self.tb.add_image("disparity", viz.colorize(disp[0].detach().float().cpu().numpy()), step, dataformats="HWC")
        if uncertainty is not None:
            self.tb.add_image(
                "uncertainty", viz.gray(uncertainty[0].detach().float().cpu().numpy()), step, dataformats="HWC"
            )
        self.tb.add_image("input", color.cpu(), step)

    def records(self) -> list[dict]:
        return [json.loads(x) for x in self.path.read_text().splitlines()] if self.path.exists() else []
