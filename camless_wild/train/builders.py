"""What a run trains: the network (NHWC), its optimizer (three learning-rate groups) and, across processes, DDP."""

from __future__ import annotations

import torch

from camless_wild.config import TrainConfig
from camless_wild.networks.model import CamLessModel
from camless_wild.train.focal_refinement import FocalRefinement
from camless_wild.train.optimizer import Adam, fused_supported


def build_model(options, device: torch.device, kernels: str = "fast") -> CamLessModel:
    """The network, NHWC (channels_last): the same numbers as NCHW, ~10 % faster on the CPU."""
    model = CamLessModel(options).to(device, memory_format=torch.channels_last)
    model.kernels = kernels
    return model


def build_optimizer(
    model: CamLessModel, cfg: TrainConfig, device: torch.device, refinement: FocalRefinement | None = None
) -> torch.optim.Optimizer:
    """Adam with three groups: the networks (lr), the camera heads' biases (camera_lr: the K they start from) and the
    per-video focal scales of --refine-focal (refine_focal_lr); with --kernels fast one fused kernel where torch has
    one (ViewAdam), with reference torch's Adam as a loop over the parameters."""
    cam = model.pose_camera.camera
    cam_bias = [cam.inconv1.bias, cam.inconv2.bias]
    rest = [p for p in model.parameters() if all(p is not b for b in cam_bias)]
    groups = [
        {"params": rest, "lr": cfg.lr},
        {"params": cam_bias, "lr": cfg.camera_lr if cfg.camera_lr is not None else cfg.lr},
    ]
    if refinement is not None:
        groups.append({"params": [refinement.log_scale], "lr": cfg.refine_focal_lr})
    if cfg.kernels == "reference":
        return torch.optim.Adam(groups, foreach=False, fused=False)
    return Adam(groups, fused=fused_supported(device.type))  # one kernel for all parameters: 3x faster than the loop


def ddp(model: CamLessModel, cfg: TrainConfig, info) -> torch.nn.Module:
    m = model.options
    # DDP waits for a gradient of every parameter unless told otherwise: with K, pose or depth given, K frozen in the
    # warm-up, or the principal point held at the centre, some heads get none in a step
    unused = (
        m.k_from_data
        or m.pose == "given"
        or m.depth == "given"
        or cfg.camera_warmup > 0
        or m.principal_point == "centre"
    )
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[info.local_rank] if info.device.type == "cuda" else None, find_unused_parameters=unused
    )
