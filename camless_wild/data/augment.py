"""Augmentation (METHOD.md section 4): one draw per sample shared by its three frames.

Horizontal flip (p = 0.5) applies to every frame of the sample, the network input and the loss frames alike
(geometry must stay consistent); colour jitter (brightness, contrast, saturation +-0.2, hue +-0.1, in a random
order) applies to the network input only. With learned K a flipped image is just another camera; with given K the
principal point flips (cx -> W - 1 - cx in pixels, geometry.flip_intrinsics); given poses are mirrored (T -> F T F, F = diag(-1, 1, 1, 1)).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torchvision.transforms.functional as TF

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


# hsv -> rgb: sector i = floor(6 h) picks each output channel from (v, q, p, t); rows r, g, b, columns i = 0..5
_SECTOR_PICK = torch.tensor([[0, 1, 2, 2, 3, 0], [3, 0, 0, 1, 2, 2], [2, 2, 3, 0, 0, 1]])


def adjust_hue(img: torch.Tensor, hue: float) -> torch.Tensor:
    """[...,3,H,W] float in [0,1] -> hue rotated by `hue` turns; torchvision's adjust_hue bit for bit (the same HSV
    formulas), 3x faster: hsv -> rgb gathers each channel from (v, q, p, t) instead of an einsum over six one-hot masks."""
    r, g, b = img.unbind(-3)
    maxc = img.amax(-3)
    minc = img.amin(-3)
    eqc = maxc == minc
    cr = maxc - minc
    ones = torch.ones_like(maxc)
    s = cr / torch.where(eqc, ones, maxc)
    div = torch.where(eqc, ones, cr)
    rc, gc, bc = (maxc - r) / div, (maxc - g) / div, (maxc - b) / div
    hr = (maxc == r) * (bc - gc)
    hg = ((maxc == g) & (maxc != r)) * (2.0 + rc - bc)
    hb = ((maxc != g) & (maxc != r)) * (4.0 + gc - rc)
    h = torch.fmod((hr + hg + hb) / 6.0 + 1.0, 1.0)
    h = (h + hue) % 1.0
    sector = torch.floor(h * 6.0)
    f = h * 6.0 - sector
    v = maxc
    choices = torch.stack(
        (
            v,
            torch.clamp(v * (1.0 - s * f), 0.0, 1.0),  # q
            torch.clamp(v * (1.0 - s), 0.0, 1.0),  # p
            torch.clamp(v * (1.0 - s * (1.0 - f)), 0.0, 1.0),  # t
        ),
        -3,
    )
    pick = _SECTOR_PICK.to(img.device)[:, sector.to(torch.int64) % 6]  # [3, ..., H, W]
    return torch.gather(choices, -3, pick.movedim(0, -3))


def jitter(img: torch.Tensor, p: AugmentParams) -> torch.Tensor:
    """[...,3,H,W] in [0,1] -> the same colour transform as torchvision's ColorJitter with these parameters."""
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


FLIP = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))


def apply(sample: dict, p: AugmentParams) -> dict:
    """sample["color"] {k: [3,H,W]} -> adds "color_aug"; flips everything geometric when p.flip."""
    if p.flip:
        sample["color"] = {k: v.flip(-1) for k, v in sample["color"].items()}
        if "K_norm" in sample:
            sample["K_norm"] = flip_intrinsics(sample["K_norm"], sample["color"][0].shape[-1])
        if "T" in sample:
            sample["T"] = {k: (FLIP @ t.double() @ FLIP).to(t.dtype) for k, t in sample["T"].items()}
        if "depth" in sample:
            sample["depth"] = sample["depth"].flip(-1)
    sample["color_aug"] = {k: jitter(v, p) for k, v in sample["color"].items()}
    sample["flipped"] = torch.tensor(p.flip)
    return sample
