"""Pictures: colour maps for disparity and uncertainty, side-by-side panels, PNG writing."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# a perceptual dark-to-bright map (magma-like) as 5 control points, interpolated to 256 entries
_CTRL = np.array([[0, 0, 4], [81, 18, 124], [183, 55, 121], [252, 137, 97], [252, 253, 191]], np.float32)
LUT = np.stack([np.interp(np.linspace(0, 4, 256), np.arange(5), _CTRL[:, c]) for c in range(3)], 1).astype(np.uint8)


def colorize(values: np.ndarray, vmin: float | None = None, vmax: float | None = None, percentile: float = 95.0) -> np.ndarray:
    """[H,W] floats -> [H,W,3] uint8 RGB; default range 0 .. the given percentile (as monodepth2 shows disparity)."""
    v = values.astype(np.float32)
    lo = float(np.nanmin(v)) if vmin is None else vmin
    hi = float(np.nanpercentile(v, percentile)) if vmax is None else vmax
    if vmin is None:
        lo = min(lo, 0.0) if lo >= 0 else lo
    x = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1)
    return LUT[(x * 255).astype(np.uint8)]


def gray(values: np.ndarray, vmin: float = 0.0, vmax: float = 1.0) -> np.ndarray:
    x = np.clip((values.astype(np.float32) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    g = (x * 255).astype(np.uint8)
    return np.stack([g, g, g], -1)


def save_png(path: Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    tmp.replace(path)
    return path


def stack(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Images of equal width stacked vertically with white padding."""
    w = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        if r.shape[1] != w:
            r = cv2.resize(r, (w, int(round(r.shape[0] * w / r.shape[1]))), interpolation=cv2.INTER_NEAREST)
        out += [r, np.full((pad, w, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], 0)
