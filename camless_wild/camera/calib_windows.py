"""Which windows of a video self-calibration reconstructs (selfcalib.py): candidate windows per segment, each scored
by the rotation a cheap two-view estimate sees across it (ORB matches, an essential matrix at a guessed focal length),
and the best non-overlapping few; the cost per video is bounded whatever its length."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from camless_wild.camera.rotations import largest_angle_deg

WINDOW_IMAGES = 30  # frames per window given to COLMAP
STRIDE = 2  # take every 2nd stored frame where the segment is long enough: twice the rotation and baseline per window
CANDIDATE_STEP = 10  # stored frames between the starts of candidate windows
MIN_IMAGES = 16  # a shorter segment gives no window
MAX_WINDOWS = 3
MAX_CANDIDATES = 24
GUESS_F_NORM = 0.7  # the focal length (f/W) the two-view scores assume; they only rank windows
# a window repeats another when its frames' median distance to the nearest frame of the other (mean |difference| of
# 40x12 gray thumbnails, levels of 255) is under this; measured: a looped real clip 0.00, distinct windows of a real
# drive >= 10, of our streets >= 20
REPEAT_MAD = 3.0


@dataclass(frozen=True)
class Window:
    frames: tuple[int, ...]  # indices of the stored frames it uses

    @property
    def span(self) -> tuple[int, int]:
        return self.frames[0], self.frames[-1] + 1

    def overlaps(self, other: Window) -> bool:
        a, b = self.span
        c, d = other.span
        return a < d and c < b


def candidate_windows(segments: np.ndarray) -> list[Window]:
    """Per segment (a run of equal values in `segments`, one per stored frame), windows of WINDOW_IMAGES frames at
    STRIDE (or every frame, when the segment is too short for that), starting every CANDIDATE_STEP frames (and one
    ending at the segment's end); at most MAX_CANDIDATES, evenly spread over the video."""
    out: list[Window] = []
    seg = np.asarray(segments)
    starts = np.r_[0, np.nonzero(np.diff(seg))[0] + 1]
    ends = np.r_[starts[1:], len(seg)]
    for s0, s1 in zip(starts, ends):
        n = s1 - s0
        if n < MIN_IMAGES:
            continue
        # every STRIDE-th frame where two such windows fit in the segment, else every frame
        stride = STRIDE if n >= 2 * ((WINDOW_IMAGES - 1) * STRIDE + 1) else 1
        # a short segment gives two windows of half its frames (at least MIN_IMAGES each): a real clip of 51 frames
        # had no two independent windows of 30
        count = min(WINDOW_IMAGES, (n + stride - 1) // stride, max(MIN_IMAGES, n // 2))
        span = (count - 1) * stride + 1
        starts = list(range(s0, s1 - span + 1, CANDIDATE_STEP))
        if starts[-1] != s1 - span:
            starts.append(s1 - span)
        out += [Window(tuple(range(a, a + span, stride))) for a in starts]
    if len(out) > MAX_CANDIDATES:
        pick = np.unique(np.round(np.linspace(0, len(out) - 1, MAX_CANDIDATES)).astype(int))
        out = [out[i] for i in pick]
    return out


def dense(w: Window, images: int = WINDOW_IMAGES) -> Window:
    """The middle `images` consecutive frames of w's stretch (every frame, not every STRIDE-th): half the rotation
    between neighbouring images, for a window whose images turned too far apart to be matched."""
    a, b = w.span
    n = min(images, b - a)
    start = a + (b - a - n) // 2
    return Window(tuple(range(start, start + n)))


def thumbnail(jpeg: bytes) -> np.ndarray:
    """A frame's 40x12 gray thumbnail [12, 40] float32 (decoded at 1/8 scale, then area-averaged)."""
    import cv2  # lazy: spares importing cv2

    g = cv2.imdecode(np.frombuffer(bytes(jpeg), np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    if g is None:
        raise ValueError("not a decodable JPEG")
    return cv2.resize(g, (40, 12), interpolation=cv2.INTER_AREA).astype(np.float32)


def repeats(a: np.ndarray, b: np.ndarray) -> bool:
    """Thumbnails [A, 12, 40] and [B, 12, 40] of two windows' frames -> whether either window repeats the other's frames
    (a looped or re-uploaded stretch of video: the same images are not a second, independent view of the camera)."""
    d = np.abs(a[:, None] - b[None]).mean(axis=(2, 3))  # [A, B]
    return bool(min(np.median(d.min(axis=1)), np.median(d.min(axis=0))) < REPEAT_MAD)


def gray_frame(jpeg: bytes) -> np.ndarray:
    import cv2  # lazy: spares importing cv2

    g = cv2.imdecode(np.frombuffer(bytes(jpeg), np.uint8), cv2.IMREAD_GRAYSCALE)
    if g is None:
        raise ValueError("not a decodable JPEG")
    return g


def orb_features(
    gray: np.ndarray, n: int = 1000, static: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """ORB keypoint positions [K, 2] and descriptors of a grayscale frame, none where `static` [H, W] bool is set."""
    import cv2  # lazy: spares importing cv2

    keep = None if static is None else np.where(static, 0, 255).astype(np.uint8)
    k, d = cv2.ORB_create(n).detectAndCompute(gray, keep)
    return np.array([p.pt for p in k], np.float64).reshape(-1, 2), d


def two_view_rotation(
    f0: tuple[np.ndarray, np.ndarray | None],
    f1: tuple[np.ndarray, np.ndarray | None],
    size: tuple[int, int],
    f_px: float,
) -> np.ndarray | None:
    """The rotation from frame 0 to frame 1 from their ORB features (orb_features): ratio-tested matches and an essential
    matrix at focal f_px with the principal point at the centre of frames of `size` (W, H); None when too few matches
    survive."""
    import cv2  # lazy: spares importing cv2

    (p0, d0), (p1, d1) = f0, f1
    if d0 is None or d1 is None or len(p0) < 20 or len(p1) < 20:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d0, d1, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 20:
        return None
    a = p0[[m.queryIdx for m in good]]
    b = p1[[m.trainIdx for m in good]]
    w, h = size
    K = np.array([[f_px, 0, (w - 1) / 2], [0, f_px, (h - 1) / 2], [0, 0, 1.0]])
    cv2.setRNGSeed(0)  # RANSAC draws from OpenCV's thread RNG: the same frames, the same estimate
    try:
        E, inliers = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, 1.0, maxIters=300)
        if E is None or E.shape != (3, 3) or inliers is None or inliers.sum() < 15:
            return None
        _, R, _, _ = cv2.recoverPose(E, a, b, K, mask=inliers)
    except cv2.error:  # the five-point solver asserts on degenerate samples (OpenCV 5.1: solvePoly)
        return None
    return R


def window_score(
    features: Callable[[int], tuple], w: Window, size: tuple[int, int], f_px: float, samples: int = 5
) -> float:
    """The largest angle (degrees) between the orientations of `samples` frames spread over the window, chained from
    two-view estimates between neighbours (a pair without an estimate counts as no rotation); features(i) gives frame
    i's orb_features."""
    idx = [w.frames[int(round(i))] for i in np.linspace(0, len(w.frames) - 1, samples)]
    Rs = [np.eye(3)]
    for i, j in zip(idx, idx[1:]):
        R = two_view_rotation(features(i), features(j), size, f_px)
        Rs.append((R if R is not None else np.eye(3)) @ Rs[-1])
    return largest_angle_deg(Rs)


def choose_windows(
    candidates: list[Window],
    scores: Sequence[float],
    k: int = MAX_WINDOWS,
    same_frames: Callable[[Window, Window], bool] | None = None,
) -> list[Window]:
    """The most windows (up to k) that neither overlap nor (by same_frames, e.g. `repeats` on their thumbnails) repeat
    one another, and of those sets the one with the largest total score; best-scoring first (ties keep the earlier)."""

    n = len(candidates)
    conflict: dict[tuple[int, int], bool] = {}

    def clash(a: int, b: int) -> bool:
        if (a, b) not in conflict:
            wa, wb = candidates[a], candidates[b]
            conflict[a, b] = wa.overlaps(wb) or (same_frames is not None and same_frames(wa, wb))
        return conflict[a, b]

    for size in range(min(k, n), 0, -1):
        best: tuple[float, tuple[int, ...]] | None = None
        for combo in combinations(range(n), size):
            if any(clash(a, b) for a, b in combinations(combo, 2)):
                continue
            total = float(sum(scores[i] for i in combo))
            if best is None or total > best[0]:
                best = (total, combo)
        if best is not None:
            return [candidates[i] for i in sorted(best[1], key=lambda i: (-scores[i], i))]
    return []
