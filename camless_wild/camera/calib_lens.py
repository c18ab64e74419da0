"""Whether a video's lens bends, and where its principal point is: rules over the final fits of its reconstructions
(sfm.Fit, as dicts: `fits_of`), so that a pinhole video stays pinhole and a principal point is reported only where
independent reconstructions agree on it (docs/method.md 2d).

Each reconstruction is fitted twice at the end, k1 held at 0 and k1 free (COLMAP's SIMPLE_RADIAL, lens.py). Measured on
the windows of `benchmarks/calibrate.py` (30 frames at stride 2): a pinhole street's k1 -0.003 +- 0.011, the k1 -0.10
street's -0.103 +- 0.007 and the k1 -0.25 street's -0.254 +- 0.005 (sigma from the adjustment's covariance); the mean
reprojection error drops by only 1.4 % on the k1 -0.10 street (the pinhole fit absorbs the bend into f, +17 %, and the
principal point), so the test is k1's own significance, not the error saved. The long reconstruction of a video
whose windows show a bend is made on its keypoints undistorted with their lens (selfcalib.py,
feature_store.FrameStore.undistorted): mapped as a pinhole on the
bent frames of the k1 -0.25 street it turned 68 degrees where the camera turned 7, and holding k1 while mapping failed
too (k1 is in normalised coordinates: a start's wrong focal length bends the model by the square of its error).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

K1_SIGMAS = 4.0  # k1 counts when it is this many standard deviations from 0 ...
K1_MIN = 0.015  # ... and at least this large (a long reconstruction's sigma is small enough to see render noise)
K1_AGREE = 0.06  # the reconstructions showing k1 agree within this (max - min); measured: the k1 -0.10 street's
# windows mapped as pinholes -0.103, -0.082, -0.073
PP_AGREE = 0.02  # principal points agree within this share of W (cx) and of H (cy) (max - min)


def fit_dict(fit, width: int) -> dict | None:
    """An sfm.Fit as the numbers a window or a long reconstruction carries (f as f/W)."""
    if fit is None:
        return None
    d = fit.as_dict()
    d["f_norm"] = fit.f_px / width
    return d


def shows_k1(fit: dict | None) -> bool:
    """Whether one radial fit shows a bend: converged, k1 K1_SIGMAS standard deviations from 0 and at least K1_MIN."""
    if not fit or not fit.get("converged") or fit.get("sigma_k1") is None:
        return False
    k1 = fit["k1"]
    return abs(k1) >= K1_MIN and abs(k1) >= K1_SIGMAS * fit["sigma_k1"]


def _bent(radial_fits: Sequence[dict | None]) -> tuple[list[dict], list[dict]]:
    """(the fits that converged, the largest set of those showing k1 of one sign within K1_AGREE of each other)."""
    converged = [f for f in radial_fits if f and f.get("converged")]
    showing = sorted((f for f in converged if shows_k1(f)), key=lambda f: f["k1"])
    best: list[dict] = []
    for i, a in enumerate(showing):
        run = [b for b in showing[i:] if b["k1"] - a["k1"] <= K1_AGREE and (b["k1"] > 0) == (a["k1"] > 0)]
        if len(run) > len(best):
            best = run
    return converged, best


def lens_of(radial_fits: Sequence[dict | None]) -> str:
    """'radial' when at least two of the fits that converged show k1 (shows_k1) of one sign within K1_AGREE of each
    other, and they are more than half of those that converged; 'pinhole' otherwise. One fit alone decides for itself
    (a long reconstruction)."""
    converged, agree = _bent(radial_fits)
    if len(converged) == 1:
        return "radial" if agree else "pinhole"
    return "radial" if len(agree) >= 2 and 2 * len(agree) > len(converged) else "pinhole"


def lens_estimate(radial_fits: Sequence[dict | None]) -> tuple[float, float, list[float]] | None:
    """The median (f/W, k1, principal point) of the fits that agree on a bend (those lens_of counts); None for a
    pinhole."""
    if lens_of(radial_fits) != "radial":
        return None
    _, agree = _bent(radial_fits)
    pp = np.median(np.array([f["principal_point"] for f in agree], float), axis=0)
    return float(np.median([f["f_norm"] for f in agree])), float(np.median([f["k1"] for f in agree])), list(pp)


def principal_point(fits: Sequence[dict], size: tuple[int, int]) -> tuple[list[float], str]:
    """The principal point (cx, cy) in pixels (geometry.py's convention) of the agreeing reconstructions' fits, and where
    it comes from: their median when two or more refined it and they agree within PP_AGREE ('refined'); the image
    centre otherwise ('centre')."""
    w, h = size
    pts = np.array([f["principal_point"] for f in fits if f and f.get("pp_refined")], float).reshape(-1, 2)
    if len(pts) >= 2 and np.ptp(pts[:, 0]) <= PP_AGREE * w and np.ptp(pts[:, 1]) <= PP_AGREE * h:
        return [float(v) for v in np.median(pts, axis=0)], "refined"
    return [(w - 1) / 2, (h - 1) / 2], "centre"
