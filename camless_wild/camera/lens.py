"""Radial lens distortion, COLMAP's SIMPLE_RADIAL and RADIAL models, in normalised camera coordinates:

    x_d = x_u * (1 + k1 r_u^2 + k2 r_u^4),   r_u^2 = x_u^2 + y_u^2,   pixel = (f x_d + cx, f y_d + cy)

A resize of the frames scales f and the principal point and leaves normalised coordinates, so k1 and k2, unchanged.
Barrel distortion (dashcams, action cameras) has k1 < 0. A lens is usable only where r_d(r_u) increases
(`monotone_radius`): beyond it two directions land on one pixel.
"""

from __future__ import annotations

import math

import numpy as np

UNDISTORT_ITERATIONS = 20  # Newton steps: quadratic convergence from r_u = r_d; a fixed count keeps results bit-exact


def is_pinhole(k1: float, k2: float = 0.0) -> bool:
    return k1 == 0.0 and k2 == 0.0


def radial_factor(r2: np.ndarray, k1: float, k2: float = 0.0) -> np.ndarray:
    """1 + k1 r^2 + k2 r^4 for undistorted squared radii r2."""
    return 1.0 + r2 * (k1 + k2 * r2)


def distort(x: np.ndarray, y: np.ndarray, k1: float, k2: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates -> distorted ones (same shapes)."""
    s = radial_factor(x * x + y * y, k1, k2)
    return x * s, y * s


def undistort(xd: np.ndarray, yd: np.ndarray, k1: float, k2: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Distorted normalised coordinates -> undistorted ones: Newton on r_u for r_d = r_u (1 + k1 r_u^2 + k2 r_u^4),
    started at r_u = r_d. Within `monotone_radius` the function is concave (k1 < 0, k2 <= 0) or convex (k1, k2 >= 0)
    there, so each step stays on the root's side and converges without overshoot."""
    xd, yd = np.asarray(xd, np.float64), np.asarray(yd, np.float64)
    if is_pinhole(k1, k2):
        return xd.copy(), yd.copy()
    rd = np.sqrt(xd * xd + yd * yd)
    r = rd.copy()
    for _ in range(UNDISTORT_ITERATIONS):
        r2 = r * r
        f = r * radial_factor(r2, k1, k2) - rd
        df = 1.0 + r2 * (3 * k1 + 5 * k2 * r2)
        r = r - f / np.where(df > 1e-12, df, 1e-12)
    scale = np.where(rd > 0, r / np.where(rd > 0, rd, 1.0), 1.0)
    return xd * scale, yd * scale


def monotone_radius(k1: float, k2: float = 0.0) -> float:
    """The smallest undistorted radius where d r_d / d r_u = 1 + 3 k1 r^2 + 5 k2 r^4 reaches 0 (inf when never)."""
    # roots in s = r^2 of 5 k2 s^2 + 3 k1 s + 1 = 0
    if k2 == 0.0:
        return math.inf if k1 >= 0 else math.sqrt(-1.0 / (3.0 * k1))
    disc = 9 * k1 * k1 - 20 * k2
    if disc < 0:
        return math.inf
    roots = [(-3 * k1 + sgn * math.sqrt(disc)) / (10 * k2) for sgn in (-1.0, 1.0)]
    pos = [s for s in roots if s > 0]
    return math.sqrt(min(pos)) if pos else math.inf


def max_distorted_radius(k1: float, k2: float = 0.0) -> float:
    """The largest distorted radius a monotone lens reaches (r_d at monotone_radius; inf when it never folds)."""
    r = monotone_radius(k1, k2)
    return math.inf if math.isinf(r) else float(r * radial_factor(np.float64(r * r), k1, k2))


def frame_radius(width: int, height: int, f_px: float, cx: float, cy: float) -> float:
    """The largest distorted normalised radius of a frame's pixels (to the outer edges of its corner pixels)."""
    xs = ((-0.5 - cx) / f_px, (width - 0.5 - cx) / f_px)
    ys = ((-0.5 - cy) / f_px, (height - 0.5 - cy) / f_px)
    return max(math.hypot(x, y) for x in xs for y in ys)


def covers_frame(k1: float, k2: float, width: int, height: int, f_px: float, cx: float, cy: float) -> bool:
    """Whether the lens stays monotone over the whole frame."""
    return frame_radius(width, height, f_px, cx, cy) < max_distorted_radius(k1, k2)


def undistortion_maps(size: tuple[int, int], f_px: float, cx: float, cy: float, k1: float, k2: float = 0.0):
    """cv2.remap's maps (map_x, map_y, float32 [H, W]) that turn a frame of `size` (W, H) seen through the lens into the
    pinhole frame of the same focal length and principal point (pixel centres at integers): each pinhole pixel samples
    the distorted frame where the lens put its ray. Barrel lenses (k1 < 0) sample inside the frame everywhere."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xd, yd = distort((u - cx) / f_px, (v - cy) / f_px, k1, k2)
    return (xd * f_px + cx).astype(np.float32), (yd * f_px + cy).astype(np.float32)


def undistort_image(img: np.ndarray, maps, interpolation: int | None = None) -> np.ndarray:
    """An image [H, W, C] (or [H, W]) remapped by undistortion_maps (bilinear unless told: nearest for masks), edges
    repeated."""
    import cv2  # lazy: spares importing cv2

    mode = cv2.INTER_LINEAR if interpolation is None else interpolation
    return cv2.remap(img, maps[0], maps[1], mode, borderMode=cv2.BORDER_REPLICATE)
