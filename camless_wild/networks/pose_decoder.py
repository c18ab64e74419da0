"""Pose decoder (monodepth2 shape): pose-encoder features -> axis-angle and translation."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from camless_wild.networks.matmul_conv import Conv2d

POSE_SCALE = 0.01


class PoseDecoder(nn.Module):
    """pconv0 1x1 256 (ReLU) -> pconv1 3x3 256 (ReLU) -> pconv2 3x3 256 (ReLU) -> pconv3 1x1 6; spatial mean; x0.01.

    The supplement lists padding 1 for the 1x1 layers too; that only adds a zero border whose values enter the
    spatial mean, so we use padding 0 for 1x1 (as monodepth2 does).
    """

    def __init__(self, in_ch: int):
        super().__init__()
        self.pconv0 = Conv2d(in_ch, 256, 1)
        self.pconv1 = Conv2d(256, 256, 3, padding=1)
        self.pconv2 = Conv2d(256, 256, 3, padding=1)
        self.pconv3 = Conv2d(256, 6, 1)

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feature [B,C,h,w] -> (axis-angle [B,3], translation [B,3])."""
        x = F.relu(self.pconv0(feature))
        x = F.relu(self.pconv1(x))
        x = F.relu(self.pconv2(x))
        out = POSE_SCALE * self.pconv3(x).mean(dim=(2, 3))
        return out[:, :3], out[:, 3:]
