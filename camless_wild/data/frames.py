"""Resize-and-crop geometry shared by ingest, KITTI preparation and prediction, and JPEG coding."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from camless_wild.errors import ConfigError

JPEG_QUALITY = 95


@dataclass(frozen=True)
class CropPlan:
    """Resize a (src_w, src_h) image to (resized_w, resized_h), then take the crop (x0, y0, w, h) of it."""

    src_w: int
    src_h: int
    resized_w: int
    resized_h: int
    x0: int
    y0: int
    w: int
    h: int

    @property
    def scale(self) -> tuple[float, float]:
        return self.resized_w / self.src_w, self.resized_h / self.src_h

    @property
    def crop(self) -> tuple[int, int, int, int]:
        return (self.x0, self.y0, self.w, self.h)


def parse_size(text: str, multiple: int = 32, minimum: int = 1) -> tuple[int, int]:
    """'640x192' -> (640, 192); both multiples of `multiple` (32: the encoder downsamples 32x) and >= minimum."""

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size must look like WIDTHxHEIGHT (e.g. 640x192), not '{text}'") from None
    if min(w, h) < max(1, minimum) or w % multiple or h % multiple:
        if multiple == 32:
            why = "positive multiples of 32 (the encoder downsamples 32x)"
        elif multiple == 2:
            why = f"even and at least {minimum}"
        else:
            why = f"multiples of {multiple} and at least {minimum}"
        raise ConfigError(f"size {text}: width and height must be {why}")
    return w, h


def plan_width_crop(src_w: int, src_h: int, out_w: int, out_h: int) -> CropPlan | None:
    """In-the-wild treatment: resize to width out_w keeping the aspect ratio, centre-crop to out_h rows.

    None when the resized image is not tall enough to fill the crop.
    """
    resized_h = int(round(src_h * out_w / src_w))
    if resized_h < out_h:
        return None
    return CropPlan(src_w, src_h, out_w, resized_h, 0, (resized_h - out_h) // 2, out_w, out_h)


def plan_cover_crop(src_w: int, src_h: int, out_w: int, out_h: int) -> CropPlan:
    """Any aspect: resize keeping the aspect ratio until the image covers out_w x out_h, then centre-crop.

    A frame wider than the crop is resized to the crop's height and its width is centre-cropped; a taller one is resized to
    the crop's width and its height is centre-cropped (the in-the-wild treatment).
    """
    s = max(out_w / src_w, out_h / src_h)
    rw, rh = max(out_w, int(round(src_w * s))), max(out_h, int(round(src_h * s)))
    return CropPlan(src_w, src_h, rw, rh, (rw - out_w) // 2, (rh - out_h) // 2, out_w, out_h)


def plan_direct(src_w: int, src_h: int, out_w: int, out_h: int) -> CropPlan:
    """monodepth2's treatment: stretch to (out_w, out_h), no crop."""
    return CropPlan(src_w, src_h, out_w, out_h, 0, 0, out_w, out_h)


def apply_plan(image: np.ndarray, plan: CropPlan) -> np.ndarray:
    """HxWxC uint8 at the source size -> the planned crop (INTER_AREA when shrinking, INTER_LINEAR when enlarging)."""
    if (image.shape[1], image.shape[0]) != (plan.resized_w, plan.resized_h):
        shrink = plan.resized_w < image.shape[1]
        image = cv2.resize(
            image, (plan.resized_w, plan.resized_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        )
    return np.ascontiguousarray(image[plan.y0 : plan.y0 + plan.h, plan.x0 : plan.x0 + plan.w])


def encode_jpeg(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """BGR uint8 image -> JPEG bytes as a uint8 array."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.reshape(-1)


def decode_jpeg(data: np.ndarray | bytes, rgb: bool = True) -> np.ndarray:
    """JPEG bytes -> HxWx3 uint8 (RGB by default)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if rgb else img


def image_to_tensor(rgb: np.ndarray, size: tuple[int, int] | None = None):
    """HxWx3 uint8 RGB -> [3, H, W] float32 in [0, 1]; resized directly to size=(W, H) first when given and different
    (INTER_AREA when shrinking the width, INTER_LINEAR otherwise: the training loader and the KITTI protocol)."""
    import torch  # lazy: spares importing torch

    if size is not None and rgb.shape[:2] != (size[1], size[0]):
        interp = cv2.INTER_AREA if rgb.shape[1] > size[0] else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, size, interpolation=interp)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)


def crop_to_source(
    k: np.ndarray, src_size: tuple[int, int], scale: tuple[float, float], crop: tuple[int, int, int, int]
) -> np.ndarray:
    """Normalised K of the stored crop [N,4] -> normalised K of the original frame (the inverse of geometry.adjust_intrinsics,
    pixel centres at integers: u_src = (u + x0 + 1/2) / s - 1/2)."""
    w0, h0 = src_size
    sx, sy = scale
    x0, y0, w, h = crop
    fx, fy, cx, cy = k[:, 0] * w, k[:, 1] * h, k[:, 2] * w, k[:, 3] * h
    return np.stack(
        [fx / sx / w0, fy / sy / h0, ((cx + x0 + 0.5) / sx - 0.5) / w0, ((cy + y0 + 0.5) / sy - 0.5) / h0], 1
    )
