"""SIFT descriptor matching of two frames: COLMAP's brute-force CPU matcher (exact nearest neighbours, the ratio test,
the distance bound and the cross check on angles between descriptors), as one float32 matrix product.

Why not COLMAP's own CPU matcher: for frames of 512 features or more it searches an approximate (IVF, nprobe 8) faiss
index that it trains per frame, and on two threads the same features gave other matches about once in ten runs (6 of
777 pairs of a 200-frame street: 48 matches against none, 52 against 51), which moved the video's focal length (f/W
1.0964 against 1.0923 in one window, docs/history/camera.md). Its brute-force matcher is exact and the same every time
but took 24-28 s for those pairs on two threads (the index: 8-11 s). Here: the same matches as COLMAP's brute-force
matcher (tests/test_descriptor_matching.py), in a fraction of a second.

Exact in float32: SIFT descriptors are uint8 rows scaled to norm 512, so every dot product is an integer below 2^24
(at most about 512^2) and every partial sum of non-negative products is too: the product is exact, whatever the order
of the sums, so the same on every machine and thread count.
"""

from __future__ import annotations

import numpy as np

SQ_DESCRIPTOR_NORM = 512 * 512  # COLMAP's SIFT descriptors: uint8, L2 norm 512 (with quantization error)
MAX_RATIO = 0.8  # COLMAP's defaults (SiftMatchingOptions)
MAX_DISTANCE = 0.7  # radians between the normalised descriptors


def _one_way(dots: np.ndarray, max_ratio: float, max_distance: float) -> np.ndarray:
    """dots [N1, N2] float32 -> for each row the column of its best match, -1 where none passes (COLMAP's
    FindBestMatchesOneWayBruteForce: best and second-best dot products above 0, the first column wins a tie, which then
    fails the ratio test)."""
    n1, n2 = dots.shape
    out = np.full(n1, -1, np.int64)
    if n1 == 0 or n2 == 0:
        return out
    best = np.argmax(dots, axis=1)  # the first of equal maxima, as COLMAP's strict '>' keeps
    rows = np.arange(n1)
    best_dot = dots[rows, best]
    if n2 > 1:
        rest = dots.copy()
        rest[rows, best] = -np.inf
        second_dot = np.maximum(rest.max(axis=1), 0.0)
    else:
        second_dot = np.zeros(n1, np.float32)
    inv = np.float32(1.0 / SQ_DESCRIPTOR_NORM)
    one = np.float32(1.0)
    best_dist = np.arccos(np.minimum(inv * best_dot, one))
    second_dist = np.arccos(np.minimum(inv * second_dot.astype(np.float32), one))
    ok = (best_dot > 0) & (best_dist <= np.float32(max_distance)) & (best_dist < np.float32(max_ratio) * second_dist)
    out[ok] = best[ok]
    return out


def match_descriptors(
    d1: np.ndarray,
    d2: np.ndarray,
    max_ratio: float = MAX_RATIO,
    max_distance: float = MAX_DISTANCE,
    cross_check: bool = True,
) -> np.ndarray:
    """Descriptors d1 [N1, 128] and d2 [N2, 128] (uint8, COLMAP's SIFT) -> matches [M, 2] uint32 (index in d1, index
    in d2), in order of d1: each row's nearest neighbour by angle, kept if it passes the distance bound and the ratio
    test (best < max_ratio x second best) and, with cross_check, is the nearest neighbour's own best match too."""
    a = np.ascontiguousarray(d1, np.float32)
    b = np.ascontiguousarray(d2, np.float32)
    dots = a @ b.T
    fwd = _one_way(dots, max_ratio, max_distance)
    i1 = np.flatnonzero(fwd >= 0)
    if cross_check and len(i1):
        back = _one_way(np.ascontiguousarray(dots.T), max_ratio, max_distance)
        i1 = i1[back[fwd[i1]] == i1]
    return np.stack([i1, fwd[i1]], axis=1).astype(np.uint32)
