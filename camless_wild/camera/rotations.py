"""How far a set of camera orientations turns: the angle of one rotation, the largest angle between any two, and the
range of each axis (the rotation a self-calibration sees: docs/method.md 2b)."""

from __future__ import annotations

import numpy as np


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of one rotation matrix [3, 3], in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def largest_angle_deg(rotations: list[np.ndarray]) -> float:
    """The largest rotation angle between any two of the given rotation matrices, in degrees."""
    if len(rotations) < 2:
        return 0.0
    r = np.stack(rotations)  # [N, 3, 3]
    cos = (np.einsum("aij,bij->ab", r, r) - 1) / 2  # trace(Ra Rb^T) = sum_ij Ra_ij Rb_ij
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())


def axes_ranges_deg(rotations: list[np.ndarray]) -> tuple[float, float, float]:
    """World-to-camera rotations [3, 3] -> the range (max - min, degrees) of each component of the rotation vector of
    every frame's orientation relative to the first, in the first camera's axes: (pitch, yaw, roll) for x right, y down,
    z forward."""
    if len(rotations) < 2:
        return (0.0, 0.0, 0.0)
    import cv2  # lazy: spares importing cv2

    r0 = rotations[0]
    vecs = np.array([cv2.Rodrigues(np.asarray(r @ r0.T, np.float64))[0].ravel() for r in rotations])
    return tuple(float(v) for v in np.degrees(vecs.max(0) - vecs.min(0)))
