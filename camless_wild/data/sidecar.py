"""Ground truth that travels next to a video: the synthetic world's `<stem>.npz` (depth, poses, K per frame).

Ingest looks for it by name; the shard then carries kind=synthetic, the true normalised intrinsics of the stored
frames (adjusted for resize and crop), and `depth` [N,h,w] / `pose` [N,4,4] datasets for the stored frames.
Plain videos have no sidecar.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from camless_wild.data.frames import CropPlan


def find(video: Path) -> Path | None:
    p = Path(video).with_suffix(".npz")
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return p if "camless_synthetic" in z.files else None
    except (OSError, ValueError):
        return None


def matching(video: Path, plan: CropPlan) -> Path | None:
    """The video's sidecar when it describes frames of the video's size; None for a plain video (or a stale sidecar)."""
    p = find(video)
    if p is None:
        return None
    with np.load(p, allow_pickle=False) as z:
        w, h = (int(v) for v in z["size"])
    return p if (w, h) == (plan.src_w, plan.src_h) else None


def attrs_for(video: Path, plan: CropPlan) -> dict:
    """Extra shard attributes for a video with a sidecar; {} otherwise."""
    p = matching(video, plan)
    if p is None:
        return {}
    with np.load(p, allow_pickle=False) as z:
        k = tuple(float(v) for v in z["K_normalized"])
        w, h = (int(v) for v in z["size"])
        lens = [float(v) for v in z["distortion"]] if "distortion" in z else [0.0, 0.0]
    from camless_wild.geometry import adjust_intrinsics  # imports torch (~1.6 s): only videos with a sidecar pay it

    return {
        "kind": "synthetic",
        "intrinsics_normalized": list(adjust_intrinsics(k, (w, h), plan.scale, plan.crop)),
        "intrinsics_source_normalized": list(k),
        "distortion": lens,  # the renderer's lens (k1, k2), the truth beside intrinsics_normalized
        "ground_truth": str(p),
    }


def crop_depth(depth: np.ndarray, plan: CropPlan) -> np.ndarray:
    """A depth map at the source size -> the stored crop (nearest neighbour keeps 0 = invalid exact)."""
    if (depth.shape[1], depth.shape[0]) != (plan.resized_w, plan.resized_h):
        depth = cv2.resize(depth, (plan.resized_w, plan.resized_h), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(depth[plan.y0 : plan.y0 + plan.h, plan.x0 : plan.x0 + plan.w])


def datasets_for(video: Path, plan: CropPlan, source_index: np.ndarray) -> dict[str, np.ndarray]:
    """Ground-truth datasets for the stored frames (by their source frame index); {} for a plain video."""
    p = matching(video, plan)
    if p is None:
        return {}
    with np.load(p, allow_pickle=False) as z:
        depth, poses = z["depth"], z["poses"]
    idx = np.asarray(source_index, dtype=np.int64)
    return {
        "depth": np.stack([crop_depth(depth[i], plan) for i in idx]).astype(np.float32),
        "pose": poses[idx].astype(np.float64),
    }
