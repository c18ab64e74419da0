"""Photometric refinement of each video's focal length (`--refine-focal`, an option to measure, not the default): one
learned log-scale per video multiplies the fx and fy of the K the run assigned it (its self-calibration, the pooled or
the given focal length), trained by the photometric loss with its own learning rate after its own warm-up."""

from __future__ import annotations

import torch


class FocalRefinement(torch.nn.Module):
    """log_scale [N]: one per video of the run (index = position in RunCameras.videos); zeros = the assigned K."""

    def __init__(self, n_videos: int):
        super().__init__()
        self.log_scale = torch.nn.Parameter(torch.zeros(n_videos))

    def forward(self, k_norm: torch.Tensor, video: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """k_norm [B,4] (fx/W, fy/H, cx/W, cy/H), video [B] long -> [B,4] with fx, fy times exp(log_scale[video]);
        frozen (the warm-up): the same values, no gradient to the scales."""
        s = self.log_scale[video]
        if frozen:
            s = s.detach()
        scale = torch.exp(s).to(k_norm.dtype)[:, None]
        return torch.cat([k_norm[:, :2] * scale, k_norm[:, 2:]], 1)

    def scales(self) -> list[float]:
        """exp(log_scale) per video: the factor each video's focal length is refined by."""
        return torch.exp(self.log_scale.detach().double()).tolist()
