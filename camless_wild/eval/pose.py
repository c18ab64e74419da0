"""Odometry: the 5-frame ATE of the published protocol (monodepth2's evaluate_pose, after Zhou et al.)."""

from __future__ import annotations

import numpy as np

TRACK_LENGTH = 5


def local_from_global(poses: np.ndarray) -> np.ndarray:
    """Cam-to-world poses [N,4,4] -> T_{i -> i+1} = inv(P_{i+1}) P_i [N-1,4,4] (maps frame-i points into frame i+1)."""
    return np.stack([np.linalg.inv(poses[i + 1]) @ poses[i] for i in range(len(poses) - 1)])


def chain_xyz(local: np.ndarray) -> np.ndarray:
    """Positions of a snippet: start at the origin and right-multiply the local transforms (dump_xyz)."""
    m = np.eye(4)
    xyz = [m[:3, 3].copy()]
    for t in local:
        m = m @ t
        xyz.append(m[:3, 3].copy())
    return np.array(xyz)


def ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Align by the first point and the least-squares scale s = sum(gt*pred)/sum(pred^2); sqrt(sum ||s pred - gt||^2) / N."""
    pred = pred_xyz + (gt_xyz[0] - pred_xyz[0])[None]
    denom = np.sum(pred**2)
    scale = np.sum(gt_xyz * pred) / denom if denom > 0 else 0.0
    err = pred * scale - gt_xyz
    return float(np.sqrt(np.sum(err**2)) / gt_xyz.shape[0])


def ate_windows(pred_local: np.ndarray, gt_local: np.ndarray, track_length: int = TRACK_LENGTH) -> np.ndarray:
    """One ATE per window start i (all N-1 of them; windows shorten at the end, as in the reference code)."""
    if len(pred_local) != len(gt_local):
        raise ValueError(f"{len(pred_local)} predicted and {len(gt_local)} ground-truth relative poses")
    out = []
    for i in range(len(gt_local)):
        out.append(ate(chain_xyz(gt_local[i : i + track_length - 1]), chain_xyz(pred_local[i : i + track_length - 1])))
    return np.array(out)
