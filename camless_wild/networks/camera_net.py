"""Camera network: pose-encoder features -> normalised intrinsics (fx/W, fy/H, cx/W, cy/H)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

INIT_INTRINSICS = (0.5, 0.5, 0.5, 0.5)  # fx = W/2, fy = H/2, cx = W/2, cy = H/2 (Gordon et al.)
FOCAL_EPS = 1e-4  # softplus can underflow to 0; keep focal lengths strictly positive
HEAD_SCALE = 0.01  # the heads' weights act scaled by 0.01 (like the pose head's x0.01): Adam then moves K by ~1e-3 a step


def _softplus_inverse(y: float) -> float:
    return math.log(math.expm1(y))


class CameraNet(nn.Module):
    """inconv0 1x1 256 (ReLU) -> inconv1 3x3 -> 2 (softplus) = (fx/W, fy/H); inconv2 3x3 -> 2 = (cx/W, cy/H); spatial mean.

    The two heads start with zero weights and biases giving INIT_INTRINSICS, so at init the output is exactly the
    initial camera for any input; the weights get gradients from the first step on. Not in the paper: the heads' weights
    are applied scaled by HEAD_SCALE. Adam's step is ~lr per weight whatever the gradient, so with 2304 inputs per output
    an unscaled head moved cx/W by 0.2 within 30 steps from scratch (measured); scaled, K changes ~1e-3 per step.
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
        f = F.conv2d(x, self.inconv1.weight * HEAD_SCALE, self.inconv1.bias, padding=1)
        c = F.conv2d(x, self.inconv2.weight * HEAD_SCALE, self.inconv2.bias, padding=1)
        focal = (F.softplus(f) + FOCAL_EPS).mean(dim=(2, 3))
        centre = c.mean(dim=(2, 3))
        return torch.cat([focal, centre], 1)
