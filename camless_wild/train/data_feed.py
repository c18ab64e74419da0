"""The training data of a run: the datasets of a mix, the DataLoader that feeds the steps, batches to the device."""

from __future__ import annotations

import cv2
import torch
from torch.utils.data import DataLoader

from camless_wild.config import TrainConfig
from camless_wild.data.datasets import MixSampler, TripletDataset, open_dataset, parse_mix, resolve_data


def to_device(batch: dict, device: torch.device) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = {kk: vv.to(device, non_blocking=True) for kk, vv in v.items()}
        elif isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=True)
        else:
            out[k] = v
    return out


def load_datasets(specs: list[str], mix: str | None, option: str = "--data"):
    paths = resolve_data(specs, option)
    if mix is None:
        names = list(paths)
        weights = None
    else:
        m = parse_mix(mix, list(paths))
        names = list(m)
        weights = None if None in m.values() else [m[n] for n in names]
    return [open_dataset(n, paths[n]) for n in names], weights


def _loader_worker_init(worker_id: int) -> None:
    """OpenCV on one thread in a loader worker, as torch is there: the workers' parallelism is across samples, and a
    worker's extra threads would preempt the training step's on a machine with few cores."""
    cv2.setNumThreads(1)


def train_loader(dataset: TripletDataset, sampler: MixSampler, cfg: TrainConfig, device: torch.device) -> DataLoader:
    """The training DataLoader: spawned, persistent workers with 4 batches in flight each; pinned memory for a GPU."""
    return DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.workers,
        drop_last=True,
        pin_memory=device.type == "cuda",
        persistent_workers=cfg.workers > 0,
        multiprocessing_context="spawn" if cfg.workers else None,
        prefetch_factor=4 if cfg.workers else None,
        worker_init_fn=_loader_worker_init if cfg.workers else None,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
