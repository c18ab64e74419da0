"""Camera network: pose-encoder features -> normalised intrinsics (fx/W, fy/H, cx/W, cy/H)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

INIT_INTRINSICS = (0.5, 0.5, 0.5, 0.5)  # fx = W/2, fy = H/2, cx = W/2, cy = H/2 (Gordon et al.)
FOCAL_EPS = 1e-4  # softplus can underflow to 0; keep focal lengths strictly positive


def _softplus_inverse(y: float) -> float:
    return math.log(math.expm1(y))


class CameraNet(nn.Module):
    """inconv0 1x1 256 (ReLU) -> inconv1 3x3 -> 2 (softplus) = (fx/W, fy/H); inconv2 3x3 -> 2 = (cx/W, cy/H); spatial mean.

    The two heads start with zero weights and biases giving INIT_INTRINSICS, so at init the output is exactly the
    initial camera for any input; the weights get gradients from the first step on.
    """

    def __init__(self, in_ch: int, init: tuple[float, float, float, float] = INIT_INTRINSICS):
        super().__init__()
        self.inconv0 = nn.Conv2d(in_ch, 256, 1)
        self.inconv1 = nn.Conv2d(256, 2, 3, padding=1)
        self.inconv2 = nn.Conv2d(256, 2, 3, padding=1)
        with torch.no_grad():
            for m in (self.inconv1, self.inconv2):
                m.weight.zero_()
            self.inconv1.bias.copy_(torch.tensor([_softplus_inverse(init[0] - FOCAL_EPS), _softplus_inverse(init[1] - FOCAL_EPS)]))
            self.inconv2.bias.copy_(torch.tensor([init[2], init[3]]))

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """feature [B,C,h,w] -> normalised intrinsics [B,4]."""
        x = F.relu(self.inconv0(feature))
        focal = (F.softplus(self.inconv1(x)) + FOCAL_EPS).mean(dim=(2, 3))
        centre = self.inconv2(x).mean(dim=(2, 3))
        return torch.cat([focal, centre], 1)
