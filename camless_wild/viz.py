"""Pictures: colour maps for disparity and uncertainty, side-by-side panels, PNG writing."""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import cv2
import numpy as np

from camless_wild.io import atomic_output

# magma, the perceptual map monodepth2 shows disparity with (OpenCV's 256-entry table), as RGB
LUT = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_MAGMA)[:, 0, ::-1].copy()


def colorize(
    values: np.ndarray, vmin: float | None = None, vmax: float | None = None, percentile: float = 95.0
) -> np.ndarray:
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
    with atomic_output(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {path}")
    return path


def have_matplotlib() -> bool:

    return importlib.util.find_spec("matplotlib") is not None


def _save_figure(fig, path: Path) -> Path:

    path = Path(path)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    import matplotlib.pyplot as plt  # lazy: spares importing matplotlib

    plt.close(fig)
    return path


def plot_curves(
    path: Path,
    series: dict[str, tuple[list[float], list[float]]],
    title: str = "",
    size: tuple[int, int] = (720, 300),
    hlines: dict[str, float] | None = None,
    ylabel: str = "",
    engine: str = "auto",
) -> Path:
    """A line plot {label: (x, y)} on shared axes, dashed reference lines `hlines`; matplotlib when installed (the
    [plots] extra; engine="auto"), else drawn with OpenCV (engine="opencv")."""
    if engine == "matplotlib" or (engine == "auto" and have_matplotlib()):
        import matplotlib  # lazy: spares importing matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # lazy: spares importing matplotlib

        fig, ax = plt.subplots(figsize=(size[0] / 100, size[1] / 100))
        for label, (x, y) in series.items():
            ax.plot(x, y, label=label, lw=1.8)
        for i, (label, v) in enumerate((hlines or {}).items()):
            ax.axhline(v, ls="--", lw=1.2, color=f"C{len(series) + i}", label=label)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        if ylabel:
            ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        fig.tight_layout()
        return _save_figure(fig, path)
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    ml, mr, mt, mb = 60, 160, 28, 36
    xs = [v for x, _ in series.values() for v in x]
    ys = [v for _, y in series.values() for v in y if np.isfinite(v)] + list((hlines or {}).values())
    if not xs or not ys:
        return save_png(path, img)
    x0, x1 = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    y0, y1 = min(ys), max(ys)
    pad = 0.05 * (y1 - y0 or 1)
    y0, y1 = y0 - pad, y1 + pad
    X = lambda v: int(ml + (v - x0) / (x1 - x0) * (w - ml - mr))  # noqa: E731
    Y = lambda v: int(h - mb - (v - y0) / (y1 - y0) * (h - mt - mb))  # noqa: E731
    cv2.rectangle(img, (ml, mt), (w - mr, h - mb), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(5):
        yv = y0 + (y1 - y0) * i / 4
        cv2.putText(img, f"{yv:.3g}", (4, Y(yv) + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x0 + (x1 - x0) * i / 4
        cv2.putText(img, f"{xv:.0f}", (X(xv) - 10, h - mb + 14), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]
    items = list(series.items()) + [(k, None) for k in (hlines or {})]
    for i, (label, xy) in enumerate(items):
        c = colours[i % len(colours)]
        bgr = (c[2], c[1], c[0])
        if xy is None:
            yv = hlines[label]
            for xx in range(ml, w - mr, 8):
                cv2.line(img, (xx, Y(yv)), (min(xx + 4, w - mr), Y(yv)), bgr, 1)
        else:
            pts = np.array([[X(a), Y(b)] for a, b in zip(*xy) if np.isfinite(b)], np.int32)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, bgr, 2, cv2.LINE_AA)
            elif len(pts) == 1:
                cv2.circle(img, tuple(pts[0]), 3, bgr, -1)
        cv2.putText(img, label, (w - mr + 8, mt + 14 + 16 * i), font, 0.4, bgr, 1, cv2.LINE_AA)
    cv2.putText(img, title, (ml, 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if ylabel:
        cv2.putText(img, ylabel, (ml + 4, mt + 14), font, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (w - mr - 30, h - 6), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return save_png(path, img[..., ::-1].copy())  # drawn in BGR


def plot_grid(
    path: Path,
    series: dict[str, tuple[list[float], list[float]]],
    truth: dict[str, float] | None = None,
    title: str = "",
    panel: tuple[int, int] = (420, 220),
    engine: str = "auto",
) -> Path:
    """One small plot per series, each on its own axes with its own dashed truth line, two panels a row (matplotlib when
    installed, else OpenCV)."""

    if engine == "matplotlib" or (engine == "auto" and have_matplotlib()):
        import matplotlib  # lazy: spares importing matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # lazy: spares importing matplotlib

        names = list(series)
        rows = (len(names) + 1) // 2
        fig, axes = plt.subplots(rows, 2, figsize=(2 * panel[0] / 100, rows * panel[1] / 100 + 0.3), squeeze=False)
        for i, name in enumerate(names):
            ax = axes[i // 2][i % 2]
            ax.plot(*series[name], color=f"C{i}", lw=1.8, label=name)
            if truth and name in truth:
                ax.axhline(truth[name], ls="--", color="k", lw=1, label=f"true {name}")
            ax.set_title(name, fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
        for j in range(len(names), rows * 2):
            axes[j // 2][j % 2].axis("off")
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        return _save_figure(fig, path)

    names = list(series)
    panels = []
    with tempfile.TemporaryDirectory() as d:
        for i, name in enumerate(names):
            hl = {f"true {name}": truth[name]} if truth and name in truth else None
            p = plot_curves(
                Path(d) / f"{i}.png", {name: series[name]}, title=name, size=panel, hlines=hl, engine="opencv"
            )
            panels.append(cv2.imread(str(p))[..., ::-1])
    if len(panels) % 2:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.concatenate(panels[i : i + 2], 1) for i in range(0, len(panels), 2)]
    head = np.full((26, rows[0].shape[1], 3), 255, np.uint8)
    cv2.putText(head, title, (10, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return save_png(path, np.concatenate([head] + rows, 0))


def colour_bar(height: int, vmin: float, vmax: float, width: int = 14, label_width: int = 46) -> np.ndarray:
    """A vertical magma bar (bright = vmax at the top) with its two end values written beside it: [height, w, 3]."""
    ramp = np.linspace(1.0, 0.0, height)[:, None].repeat(width, 1)
    bar = LUT[(ramp * 255).astype(np.uint8)]
    text = np.full((height, label_width, 3), 255, np.uint8)
    for y, v in ((10, vmax), (height - 4, vmin)):
        cv2.putText(text, f"{v:.3g}", (3, y), cv2.FONT_HERSHEY_SIMPLEX, 0.32, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([np.full((height, 3, 3), 255, np.uint8), bar, text], 1)


def labelled_panel(tiles: list[tuple[str, np.ndarray, tuple[float, float] | None]], title: str = "") -> np.ndarray:
    """Tiles of one height side by side, each with its label above and, where a (vmin, vmax) is given, a colour bar."""
    h = tiles[0][1].shape[0]
    cols = []
    for label, img, rng in tiles:
        if img.shape[0] != h:
            img = cv2.resize(img, (int(round(img.shape[1] * h / img.shape[0])), h), interpolation=cv2.INTER_AREA)
        body = img if rng is None else np.concatenate([img, colour_bar(h, *rng)], 1)
        head = np.full((18, body.shape[1], 3), 255, np.uint8)
        cv2.putText(head, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cols += [np.concatenate([head, body], 0), np.full((h + 18, 6, 3), 255, np.uint8)]
    row = np.concatenate(cols[:-1], 1)
    if not title:
        return row
    top = np.full((20, row.shape[1], 3), 255, np.uint8)
    cv2.putText(top, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([top, row], 0)
