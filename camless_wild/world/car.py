"""What a dashcam films of its own car and its own electronics: the bonnet (a band at the bottom that never moves) and a
burned-in overlay (a logo and a clock in the top-left corner). Drawn into the synthetic world's frames, behind options,
so that the masking of what never moves (ingest) and the calibration's robustness to it have a truth."""

from __future__ import annotations

import numpy as np

OVERLAY_BOX = (4, 4, 150, 30)  # x, y, w, h of the overlay at 640 wide (scaled with the width)


def bonnet_mask(width: int, height: int, share: float) -> np.ndarray:
    """[H, W] bool: the bonnet, its top edge at (1 - share) H at the centre, curving down to the sides."""
    if share <= 0:
        return np.zeros((height, width), bool)
    u = (np.arange(width) - (width - 1) / 2) / (width / 2)
    top = height * (1 - share) + 0.6 * height * share * u**2
    return np.arange(height)[:, None] + 0.5 >= top[None, :]


def overlay_box(width: int, height: int) -> tuple[int, int, int, int]:
    x, y, w, h = (round(v * width / 640) for v in OVERLAY_BOX)
    return x, y, min(w, width - x), min(h, height - y)


def _bonnet_colour(width: int, height: int) -> np.ndarray:
    """[H, W, 3] float: dark lacquer with a vertical gradient, a fixed highlight and a fine fixed texture."""
    rng = np.random.default_rng(12345)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    base = np.array([0.16, 0.18, 0.24]) * (0.8 + 0.4 * v[..., None] / height)
    glint = 0.35 * np.exp(-(((u - 0.62 * width) / (0.12 * width)) ** 2 + ((v - 0.93 * height) / (0.03 * height)) ** 2))
    speckle = 0.04 * rng.random((height, width))
    return np.clip(base + (glint + speckle)[..., None], 0, 1)


def draw_car(img: np.ndarray, depth: np.ndarray, bonnet: float, overlay: bool, seconds: float) -> None:
    """Draw the bonnet (share of H, 0: none) and the overlay (a clock showing `seconds` since the start) into a frame in
    place: RGB uint8 [H, W, 3], and depth [H, W] set to 0 (no ground truth) where they cover the scene."""
    import cv2  # lazy: spares importing cv2

    h, w = depth.shape
    if bonnet > 0:
        m = bonnet_mask(w, h, bonnet)
        img[m] = (_bonnet_colour(w, h)[m] * 255 + 0.5).astype(np.uint8)
        depth[m] = 0
    if overlay:
        x, y, bw, bh = overlay_box(w, h)
        img[y : y + bh, x : x + bw] = (20, 20, 20)
        depth[y : y + bh, x : x + bw] = 0
        s = int(seconds)
        text = f"CAMLESS 12:{s // 60 % 60:02d}:{s % 60:02d}"
        scale = 0.45 * w / 640
        cv2.putText(img, text, (x + 4, y + bh - 9), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 230, 60), 1, cv2.LINE_AA)
