"""Augmentation (docs/method.md section 4): one draw per sample shared by its three frames.

Horizontal flip (p = 0.5) applies to every frame of the sample, the network input and the loss frames alike
(geometry must stay consistent); colour jitter (brightness, contrast, saturation +-0.2, hue +-0.1, in a random
order) applies to the network input only. With learned K a flipped image is just another camera; with given K the
principal point flips (cx -> W - 1 - cx in pixels, geometry.flip_intrinsics); given poses are mirrored (T -> F T F, F = diag(-1, 1, 1, 1)).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from camless_wild.geometry import flip_intrinsics


@dataclass(frozen=True)
class AugmentParams:
    flip: bool
    order: tuple[int, ...]
    brightness: float
    contrast: float
    saturation: float
    hue: float

    @staticmethod
    def identity() -> AugmentParams:
        return AugmentParams(False, (0, 1, 2, 3), 1.0, 1.0, 1.0, 0.0)


def draw(
    g: torch.Generator,
    flip_p: float = 0.5,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.1,
    jitter_p: float = 1.0,
) -> AugmentParams:
    """One draw from the sample's own generator (reproducible whatever the worker or resume point)."""
    u = torch.rand(6, generator=g).tolist()
    order = tuple(torch.randperm(4, generator=g).tolist())
    flip = u[0] < flip_p
    if u[5] >= jitter_p:
        return AugmentParams(flip, (0, 1, 2, 3), 1.0, 1.0, 1.0, 0.0)
    lerp = lambda a, x: 1 - a + 2 * a * x  # noqa: E731  uniform in [1-a, 1+a]
    return AugmentParams(
        flip, order, lerp(brightness, u[1]), lerp(contrast, u[2]), lerp(saturation, u[3]), hue * (2 * u[4] - 1)
    )


# ITU-R 601 luma, torchvision's rgb_to_grayscale weights (float images)
_LUMA = (0.2989, 0.587, 0.114)


def jitter_plain(img: torch.Tensor, p: AugmentParams, adjust_hue: Callable | None = None) -> torch.Tensor:
    """[...,3,H,W] in [0,1] -> torchvision's ColorJitter with these parameters, composed from its functions (the hue
    rotation replaceable: torchvision's computes in float32 whatever the input, so a float64 reference needs another)."""
    import torchvision.transforms.functional as TF  # here only: importing torchvision costs ~2 s (networks/resnet.py)

    adjust_hue = adjust_hue or TF.adjust_hue
    for i in p.order:
        if i == 0:
            img = TF.adjust_brightness(img, p.brightness)
        elif i == 1:
            img = TF.adjust_contrast(img, p.contrast)
        elif i == 2:
            img = TF.adjust_saturation(img, p.saturation)
        elif p.hue != 0:
            img = adjust_hue(img, p.hue)
    return img


def _linear(x: np.ndarray, m: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = clamp(m [x; 1], 0, 1) per pixel: m 3x3 or 3x4 (an offset column); one OpenCV pass and a clamp."""
    cv2.transform(x, m, dst=out)
    return np.clip(out, 0.0, 1.0, out=out)


def _hue(x: np.ndarray, hue: float, out: np.ndarray) -> np.ndarray:
    """Hue rotated by `hue` turns through OpenCV's float HSV (H in degrees: the same hexcone as torchvision's)."""
    hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
    h = hsv[..., 0]
    shift = np.float32((hue % 1.0) * 360.0)
    # H + shift wrapped into [0, 360) by adding shift or shift - 360: one rounding at the result's own magnitude (a sum
    # up to 720 wrapped afterwards doubles the error) and never below 0 (HSV2RGB wraps H >= 360, not H < 0); np.mod is
    # 15x slower
    h += np.where(h >= np.float32(360.0) - shift, shift - np.float32(360.0), shift)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB, dst=out)


def jitter(img: torch.Tensor, p: AugmentParams) -> torch.Tensor:
    """[3,H,W] float32 in [0,1] -> `jitter_plain(img, p)` to float rounding (tests: within 4e-6, a thousandth of an
    8-bit level), 14-18x faster than torchvision: brightness, contrast and saturation are each one colour matrix (3x3;
    3x4 with the offset column for contrast: torchvision's blends ratio x + (1 - ratio) y with y = 0, the mean luma, the
    luma) applied by cv2.transform and clamped, the hue one OpenCV HSV round trip, all on the HxWx3 memory a decoded
    frame already has. Other shapes, dtypes and devices take jitter_plain. Hue in [-0.5, 0.5], as torchvision's."""
    if img.dim() != 3 or img.dtype != torch.float32 or img.device.type != "cpu" or img.shape[0] != 3:
        return jitter_plain(img, p)
    x = np.ascontiguousarray(img.permute(1, 2, 0).numpy())
    a, b = np.empty_like(x), np.empty_like(x)  # ping-pong buffers: the input is never written
    luma = np.array(_LUMA)
    ran = False
    for i in p.order:
        if i == 0:
            m = p.brightness * np.eye(3)
        elif i == 1:
            mean = float(luma @ np.array(cv2.mean(x)[:3]))  # the mean of the luma is the luma of the channel means
            m = np.hstack([p.contrast * np.eye(3), np.full((3, 1), (1 - p.contrast) * mean)])
        elif i == 2:
            m = p.saturation * np.eye(3) + (1 - p.saturation) * np.outer(np.ones(3), luma)
        elif p.hue != 0:
            m = None
        else:
            continue
        x = _hue(x, p.hue, a) if m is None else _linear(x, m.astype(np.float32), a)
        a, b = b, a
        ran = True
    return torch.from_numpy(x).permute(2, 0, 1) if ran else img.clone()  # identity parameters: a copy, as torchvision


FLIP = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))


def apply(sample: dict, p: AugmentParams) -> dict:
    """sample["color"] {k: [3,H,W]} -> adds "color_aug"; flips everything geometric when p.flip."""
    if p.flip:
        sample["color"] = {k: v.flip(-1) for k, v in sample["color"].items()}
        if "K_norm" in sample:
            sample["K_norm"] = flip_intrinsics(sample["K_norm"], sample["color"][0].shape[-1])
        if "T" in sample:
            sample["T"] = {k: (FLIP @ t.double() @ FLIP).to(t.dtype) for k, t in sample["T"].items()}
        for k in ("depth", "valid"):
            if k in sample:
                sample[k] = sample[k].flip(-1)
    sample["color_aug"] = {k: jitter(v, p) for k, v in sample["color"].items()}
    sample["flipped"] = torch.tensor(p.flip)
    return sample
