"""Camera network: pose-encoder features -> normalised intrinsics (fx/W, fy/H, cx/W, cy/H).

Camera models (docs/method.md section 2b, a departure from the paper):
- `square` (default): one focal length in pixels, fy_px = fx_px * pixel_aspect, initialised at fx = W/2, so fy starts at
  W/2 too. pixel_aspect is the stretch the training resize puts on square pixels (1 when the aspect is kept).
- `free` (the paper): fx and fy separate, initialised at W/2 and H/2.
Principal point: `centre` (default, fixed at cx/W = cy/H = 0.5) or `learned` (the paper, initialised at the centre).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from camless_wild.options import CAMERA_MODELS, PRINCIPAL_POINTS

INIT_INTRINSICS = (0.5, 0.5, 0.5, 0.5)  # the paper's init (Gordon et al.): fx = W/2, fy = H/2, cx = W/2, cy = H/2
FOCAL_EPS = 1e-4  # softplus can underflow to 0; keep focal lengths strictly positive
HEAD_SCALE = (
    0.01  # the heads' weights act scaled by 0.01 (like the pose head's x0.01): Adam then moves K by ~1e-3 a step
)


def _softplus_inverse(y: float) -> float:
    return math.log(math.expm1(y))


def initial_intrinsics(camera: str, ratio: float | torch.Tensor) -> tuple:
    """The normalised K the net starts from; ratio = (W/H) * pixel_aspect, so that fy/H = fx/W * ratio in `square`."""
    fx = INIT_INTRINSICS[0]
    fy = fx * ratio if camera == "square" else INIT_INTRINSICS[1]
    return fx, fy, INIT_INTRINSICS[2], INIT_INTRINSICS[3]


class CameraNet(nn.Module):
    """inconv0 1x1 256 (ReLU) -> inconv1 3x3 -> 2 (softplus) = (fx/W, fy/H); inconv2 3x3 -> 2 = (cx/W, cy/H); spatial mean.

    The two heads start with zero weights and biases giving the initial camera, so at init the output is exactly that
    camera for any input; the weights get gradients from the first step on. Not in the paper: the heads' weights are
    applied scaled by HEAD_SCALE. Adam's step is ~lr per weight whatever the gradient, so with 2304 inputs per output an
    unscaled head moved cx/W by 0.2 within 30 steps from scratch (measured); scaled, K changes ~1e-3 per step.
    In `square` only the first focal channel is read (fy follows fx); with a `centre` principal point inconv2 is not run.
    """

    def __init__(self, in_ch: int, camera: str = "square", principal_point: str = "centre"):
        super().__init__()
        if camera not in CAMERA_MODELS or principal_point not in PRINCIPAL_POINTS:
            raise ValueError(f"camera {camera!r} / principal point {principal_point!r}")
        self.camera, self.principal_point = camera, principal_point
        self.inconv0 = nn.Conv2d(in_ch, 256, 1)
        self.inconv1 = nn.Conv2d(256, 2, 3, padding=1)
        self.inconv2 = nn.Conv2d(256, 2, 3, padding=1)
        with torch.no_grad():
            for m in (self.inconv1, self.inconv2):
                m.weight.zero_()
            f = INIT_INTRINSICS[:2]
            self.inconv1.bias.copy_(
                torch.tensor([_softplus_inverse(f[0] - FOCAL_EPS), _softplus_inverse(f[1] - FOCAL_EPS)])
            )
            self.inconv2.bias.copy_(torch.tensor(INIT_INTRINSICS[2:]))

    def forward(self, feature: torch.Tensor, ratio: float | torch.Tensor = 1.0) -> torch.Tensor:
        """feature [B,C,h,w], ratio = (W/H) * pixel_aspect (float or [B]) -> normalised intrinsics [B,4]."""
        x = F.relu(self.inconv0(feature))
        f = F.conv2d(x, self.inconv1.weight * HEAD_SCALE, self.inconv1.bias, padding=1)
        focal = (F.softplus(f) + FOCAL_EPS).mean(dim=(2, 3))
        if self.camera == "square":
            r = torch.as_tensor(ratio, dtype=focal.dtype, device=focal.device).reshape(
                -1, 1
            )  # [1,1] or [B,1]: broadcasts
            focal = torch.cat([focal[:, :1], focal[:, :1] * r], 1)
        if self.principal_point == "learned":
            centre = F.conv2d(x, self.inconv2.weight * HEAD_SCALE, self.inconv2.bias, padding=1).mean(dim=(2, 3))
        else:
            centre = torch.full_like(focal, 0.5)  # (not new_full: an ONNX trace would fix the batch size)
        return torch.cat([focal, centre], 1)
