"""Static-frame removal and scene-cut detection with OpenCV's DIS optical flow."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def median(values: np.ndarray) -> float:
    """np.median of a float array, equal to it bit for bit, ~10x faster on a flow field (30,720 values: 33 us, not 350).

    np.median partitions around both middle ranks at once, which numpy's introselect does far more slowly than one rank;
    the lower middle of an even count is the largest value below the upper one. For NaN-free input (the flow is checked).
    """
    a = np.asarray(values).reshape(-1)
    k = a.size // 2
    part = np.partition(a, k)
    if a.size % 2:
        return float(part[k])
    # np.median's mean of the two middles, in the array's dtype (a float32 sum and halving for float32)
    return float((part[:k].max() + part[k]) / part.dtype.type(2))


@dataclass(frozen=True)
class MotionOptions:
    min_motion: float = (
        1.0  # px at the target size: keep a frame when the median flow from the last kept frame reaches it
    )
    flow_downscale: int = 2  # flow runs on grayscale frames downscaled by this factor; magnitudes are scaled back
    cut_residual: float = 0.12  # mean |I - warp(I_last)| (0..1 gray) above this is a scene cut
    max_gap_s: float = 2.0  # a larger time gap to the last kept frame starts a new segment
    min_segment: int = 3  # segments shorter than this are dropped

    def as_attrs(self) -> dict:
        return {f"filter_{k}": v for k, v in self.__dict__.items()}


@dataclass
class Decision:
    keep: bool
    new_segment: bool
    motion: float  # median flow magnitude to the last kept frame, px at the target size (0 for a segment start)
    reason: str  # kept | start | static | cut | gap | flow_failed


class MotionFilter:
    """Feed frames in time order; decides which to keep and where segments start.

    Deterministic for the same inputs (OpenCV runs single-threaded in ingest workers).
    """

    def __init__(self, options: MotionOptions = MotionOptions()):
        self.o = options
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        self.last: np.ndarray | None = None
        self.last_t: float | None = None
        self.grid: tuple[np.ndarray, np.ndarray] | None = None

    def _gray(self, bgr: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        f = self.o.flow_downscale
        if f > 1:
            g = cv2.resize(g, (g.shape[1] // f, g.shape[0] // f), interpolation=cv2.INTER_AREA)
        return g

    def _residual(self, prev: np.ndarray, cur: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> float:
        h, w = cur.shape
        if self.grid is None or self.grid[0].shape != (h, w):
            xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            self.grid = (xs, ys)
        # flow maps prev -> cur: prev(x) ~ cur(x + flow(x)); sample cur there and compare with prev
        warped = cv2.remap(cur, self.grid[0] + fx, self.grid[1] + fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        m = 8 // self.o.flow_downscale or 1  # ignore a border where the warp has no data
        return cv2.mean(cv2.absdiff(warped[m:-m, m:-m], prev[m:-m, m:-m]))[0] / 255.0

    def update(self, bgr: np.ndarray, t: float) -> Decision:
        cur = self._gray(bgr)
        if self.last is None:
            return self._start(cur, t, "start")
        if t - self.last_t > self.o.max_gap_s:
            return self._start(cur, t, "gap")
        flow = self.dis.calc(self.last, cur, None)
        if not np.isfinite(flow).all():
            return self._start(cur, t, "flow_failed")
        fx, fy = cv2.split(flow)
        if self._residual(self.last, cur, fx, fy) > self.o.cut_residual:
            return self._start(cur, t, "cut")
        motion = median(cv2.magnitude(fx, fy)) * self.o.flow_downscale
        if motion >= self.o.min_motion:
            self.last, self.last_t = cur, t
            return Decision(True, False, motion, "kept")
        return Decision(False, False, motion, "static")

    def reset(self) -> None:
        """Forget the last kept frame: the next frame starts a new segment (e.g. after damaged packets)."""
        self.last = None

    def _start(self, cur: np.ndarray, t: float, reason: str) -> Decision:
        self.last, self.last_t = cur, t
        return Decision(True, True, 0.0, reason)
