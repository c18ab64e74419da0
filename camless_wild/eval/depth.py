"""Depth metrics exactly as the published KITTI protocol (monodepth2's evaluate_depth)."""

from __future__ import annotations

import cv2
import numpy as np

METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
MIN_EVAL_DEPTH = 1e-3
MAX_EVAL_DEPTH = 80.0
GARG = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Metrics over the valid pixels of one image (1-D arrays of matching depths)."""
    gt = gt.astype(np.float64)
    pred = pred.astype(np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "delta1": float(np.mean(thresh < 1.25)),
        "delta2": float(np.mean(thresh < 1.25**2)),
        "delta3": float(np.mean(thresh < 1.25**3)),
    }


def garg_mask(height: int, width: int) -> np.ndarray:
    """Garg/Eigen crop: rows [0.40810811 H, 0.99189189 H), cols [0.03594771 W, 0.96405229 W), truncated to int."""
    r0, r1, c0, c1 = (np.array(GARG) * np.array([height, height, width, width])).astype(np.int32)
    m = np.zeros((height, width), bool)
    m[r0:r1, c0:c1] = True
    return m


def disp_to_gt_size(scaled_disp: np.ndarray, height: int, width: int) -> np.ndarray:
    """Network disparity (scaled to the depth range) at its own size -> depth at the ground-truth size (bilinear on disparity)."""
    d = cv2.resize(scaled_disp.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    return 1.0 / d


def evaluate_depth(
    gts: list[np.ndarray],
    preds: list[np.ndarray],
    median_scaling: bool = True,
    garg_crop: bool = True,
    min_depth: float = MIN_EVAL_DEPTH,
    max_depth: float = MAX_EVAL_DEPTH,
    mask: str = "range",
) -> dict:
    """gts and preds: depth maps of equal sizes per image. Averages per-image metrics; reports the scale ratios.

    mask "range": min_depth < gt < max_depth (and the Garg crop if garg_crop), monodepth2's rule for the `eigen` split;
    "positive": gt > 0 only, no crop, no cap (its rule for every other split, e.g. eigen_benchmark). Predictions are
    clamped to [min_depth, max_depth] after median scaling in both.
    """
    if mask not in ("range", "positive"):
        raise ValueError(f"mask must be range or positive, not {mask!r}")
    per_image, ratios = [], []
    for gt, pred in zip(gts, preds):
        h, w = gt.shape
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in size")
        if mask == "positive":
            valid = gt > 0
        else:
            valid = (gt > min_depth) & (gt < max_depth)
            if garg_crop:
                valid &= garg_mask(h, w)
        g, p = gt[valid], pred[valid].astype(np.float64)
        if g.size == 0:
            continue
        if median_scaling:
            r = float(np.median(g) / np.median(p))
            ratios.append(r)
            p = p * r
        p = np.clip(p, min_depth, max_depth)
        per_image.append(compute_errors(g, p))
    if not per_image:
        raise ValueError("no image had valid ground-truth pixels")
    out = {k: float(np.mean([m[k] for m in per_image])) for k in METRIC_KEYS}
    out["n_images"] = len(per_image)
    if ratios:
        out["scale_median"] = float(np.median(ratios))
        out["scale_std"] = float(np.std(ratios / np.median(ratios)))
    return out
