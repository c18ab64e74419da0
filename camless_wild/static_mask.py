"""What never moves in a video while its scene does: a bonnet, a dashboard edge, a logo, a burned-in timestamp (docs/method.md
2d). Found from the stored frames, stored with the shard (shards.write_camera), kept out of the self-calibration's
features (COLMAP's masks, feature_store.py) and out of the photometric loss (losses.total_loss's `valid`).

A pixel is static when its gray level stays within STATIC_LEVELS over nearly all pairs of frames GAP apart (the
PERCENTILE of its absolute differences), while the frame as a whole changes (the median pixel's difference is at least
MOVING_LEVELS: a camera that stands still shows no static part, everything is). Static pixels are kept only in
connected parts of at least MIN_AREA of the frame that carry texture (TEXTURED of their pixels with a gradient of
EDGE_LEVELS or more, 2 pixels inside the part): a uniform sky stays the same from frame to frame too, but holds nothing to match and is scene.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SAMPLES = 40  # frames read, evenly spread over the video
GAP = 4  # stored frames between the two frames of a pair
PERCENTILE = 90
STATIC_LEVELS = 3.0  # of 255 (JPEG and video coding move a still pixel by 1-2)
MOVING_LEVELS = 4.0
MIN_AREA = 0.002
EDGE_LEVELS = 12.0
TEXTURED = 0.05


def find_static(gray: Callable[[int], np.ndarray], n: int) -> np.ndarray | None:
    """gray(i): stored frame i as a gray uint8 [H, W], of n frames -> the static mask [H, W] bool, None when nothing
    is static (or the video is too short or does not move to tell)."""
    import cv2  # lazy: spares importing cv2

    if n < GAP + 2:
        return None
    starts = np.unique(np.linspace(0, n - 1 - GAP, min(SAMPLES, n - GAP)).round().astype(int))
    diffs, frames = [], []
    for i in starts:
        a = gray(int(i)).astype(np.float32)
        b = gray(int(i) + GAP).astype(np.float32)
        diffs.append(np.abs(a - b))
        frames.append(a)
    d = np.stack(diffs)  # [P, H, W]
    if np.median(d) < MOVING_LEVELS:
        return None  # the scene does not move: no part can be told apart by standing still
    still = np.percentile(d, PERCENTILE, axis=0) <= STATIC_LEVELS
    still = cv2.morphologyEx(still.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    still = cv2.morphologyEx(still, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    median = np.median(np.stack(frames), axis=0).astype(np.float32)
    edges = np.hypot(cv2.Sobel(median, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(median, cv2.CV_32F, 0, 1, ksize=3)) / 4
    count, labels, stats, _ = cv2.connectedComponentsWithStats(still, connectivity=8)
    h, w = still.shape
    keep = np.zeros(count, bool)
    # texture inside each part only: the edge between a flat part and the moving scene is the scene's
    inside = cv2.erode(still, np.ones((5, 5), np.uint8)).astype(bool)
    textured = np.bincount(labels.ravel(), weights=((edges >= EDGE_LEVELS) & inside).ravel(), minlength=count)
    for k in range(1, count):
        area = stats[k, cv2.CC_STAT_AREA]
        keep[k] = area >= MIN_AREA * h * w and textured[k] >= TEXTURED * area
    mask = keep[labels]
    if not mask.any():
        return None
    # a 2-pixel margin: SIFT's support and the loss's 3x3 SSIM windows reach over the edge of what stands still
    return cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
