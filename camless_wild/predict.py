"""`camless predict`: depth and uncertainty for images, folders and videos, at the input resolution.

The fully convolutional depth net runs once on the whole frame (resized to the train width keeping its aspect, padded to
a multiple of 32 rows), so there are no seams. A video gets one colour range (no flicker), disparity / uncertainty
PNGs per frame, one float16 depth array [N, H, W] and a side-by-side mp4 (input | disparity | uncertainty).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
import torch

from camless_wild import viz
from camless_wild.data.frames import image_to_tensor, plan_direct
from camless_wild.data.video import VIDEO_EXTENSIONS, DecodeStats, iter_subsampled, probe
from camless_wild.errors import DataError, SourceError
from camless_wild.inference import LoadedModel, scaled_disparity
from camless_wild.io import atomic_output, atomic_replace

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}


SAVE_KEYS = ("disp", "unc", "depth")  # --save: disparity PNG, uncertainty PNG, depth array (float16)
PAD = 32  # the encoder downsamples 32x


@dataclass
class Prediction:
    disparity: np.ndarray  # [H, W] at the input resolution, 1/depth (relative)
    uncertainty: np.ndarray | None
    depth: np.ndarray  # relative depth (times --scale when given)


def parse_save(text: str) -> tuple[str, ...]:
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in keys if k not in SAVE_KEYS]
    if bad or not keys:
        raise DataError(f"--save takes a comma list of {', '.join(SAVE_KEYS)}, not '{text}'")
    return keys


@torch.no_grad()
def predict_image(loaded: LoadedModel, rgb: np.ndarray, scale: float = 1.0) -> Prediction:
    """Resize to the train width keeping the aspect ratio (as in training), pad the rows to a multiple of 32 by
    reflection, one pass of the depth net over the whole frame, crop the padding, back to the input resolution."""
    w, _ = loaded.size
    H0, W0 = rgb.shape[:2]
    rh = max(1, int(round(H0 * w / W0)))
    resized = cv2.resize(rgb, (w, rh), interpolation=cv2.INTER_AREA if w < W0 else cv2.INTER_LINEAR)
    pad = (-rh) % PAD
    top = pad // 2
    if pad:
        resized = cv2.copyMakeBorder(resized, top, pad - top, 0, 0, cv2.BORDER_REFLECT_101)
    disp_s, unc_s = loaded.run_depth(image_to_tensor(resized)[None])
    opts = loaded.model.options
    disp = scaled_disparity(disp_s, opts.min_depth, opts.max_depth)[0, 0, top : top + rh].float().cpu().numpy()
    d = cv2.resize(disp, (W0, H0), interpolation=cv2.INTER_LINEAR)
    u = None
    if unc_s is not None:
        u = cv2.resize(unc_s[0, 0, top : top + rh].float().cpu().numpy(), (W0, H0), interpolation=cv2.INTER_LINEAR)
    return Prediction(d, u, (scale / d).astype(np.float32))


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files and folders -> image and video files; a file that is neither (by extension) is refused with one clear line."""
    known = IMAGE_EXTENSIONS | VIDEO_EXTENSIONS
    out: list[Path] = []
    for a in inputs:
        p = Path(a)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in known)
        elif p.is_file():
            if p.suffix.lower() not in known:
                raise DataError(
                    f"{p} is neither an image ({', '.join(sorted(IMAGE_EXTENSIONS))}) nor a video "
                    f"({', '.join(sorted(VIDEO_EXTENSIONS))}); pass images, videos or folders of them"
                )
            out.append(p)
        else:
            raise DataError(f"input {p} does not exist")
    if not out:
        raise DataError(f"no images or videos in {' '.join(inputs)}")
    return out


class ColourRange:
    """One disparity colour range per video, fixed by its first frame (0 .. 1.2 x its 95th percentile): no flicker."""

    def __init__(self) -> None:
        self.vmax: float | None = None

    def __call__(self, disparity: np.ndarray) -> np.ndarray:
        if self.vmax is None:
            self.vmax = 1.2 * float(np.percentile(disparity, 95))
        return viz.colorize(disparity, 0.0, self.vmax)


def side_by_side(rgb: np.ndarray, disp_rgb: np.ndarray, pred: Prediction, even: bool = False) -> np.ndarray:
    """input | disparity | uncertainty (when the model has it); `even` trims to even sizes for H.264."""
    panels = [rgb, disp_rgb]
    if pred.uncertainty is not None:
        panels.append(viz.gray(pred.uncertainty, 0.0, max(1e-3, float(np.percentile(pred.uncertainty, 99)))))
    side = np.concatenate(panels, 1)
    if even:
        side = side[: side.shape[0] // 2 * 2, : side.shape[1] // 2 * 2]
    return np.ascontiguousarray(side)


def save_pngs(out: Path, stem: str, disp_rgb: np.ndarray, pred: Prediction, save: tuple[str, ...]) -> list[Path]:
    files = []
    if "disp" in save:
        files.append(viz.save_png(out / f"{stem}_disp.png", disp_rgb))
    if "unc" in save and pred.uncertainty is not None:
        files.append(viz.save_png(out / f"{stem}_uncertainty.png", viz.gray(pred.uncertainty)))
    return files


class DepthArray:
    """Frames' depth appended as float16 to a temp file, then written as one .npy [N, H, W] (atomically)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.raw = self.path.with_name(self.path.name + ".part")
        self.f = open(self.raw, "wb")
        self.shape: tuple[int, int] | None = None
        self.n = 0

    def add(self, depth: np.ndarray) -> None:
        self.shape = self.shape or depth.shape
        self.f.write(np.ascontiguousarray(depth, dtype=np.float16).tobytes())
        self.n += 1

    def close(self) -> Path | None:
        self.f.close()
        if not self.n:
            self.raw.unlink(missing_ok=True)
            return None
        with atomic_output(self.path) as tmp, open(tmp, "wb") as f, open(self.raw, "rb") as src:
            np.lib.format.write_array_header_1_0(
                f, {"descr": np.dtype(np.float16).str, "fortran_order": False, "shape": (self.n, *self.shape)}
            )
            while chunk := src.read(1 << 24):
                f.write(chunk)
        self.raw.unlink(missing_ok=True)
        return self.path


def video_frames(path: Path, fps: float | None) -> Iterator[tuple[int, np.ndarray, float, int]]:
    """(source frame index, RGB frame at the source size, frame rate, frames expected) for every frame, or the first at
    each 1/fps tick."""

    info = probe(path)
    rate = info.fps or 25.0
    expected = info.declared_frames if not fps else int(info.duration_s * fps) + 1 if info.duration_s else 0
    plan = plan_direct(info.width, info.height, info.width, info.height)
    for _, i, bgr in iter_subsampled(path, fps or 0.0, plan, DecodeStats(), info.rotation):
        yield i, np.ascontiguousarray(bgr[..., ::-1]), rate, expected


def predict(
    loaded: LoadedModel,
    inputs: list[str],
    out: Path,
    scale: float = 1.0,
    fps: float | None = None,
    save: tuple[str, ...] = SAVE_KEYS,
    on_item: Callable[[str, str], None] | None = None,
    on_frame: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Every input -> files in out/; a file that cannot be read is reported and skipped. on_frame(name, done, expected)."""

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"images": 0, "frames": 0, "videos": 0, "skipped": [], "files": 0}
    for p in expand_inputs(inputs):
        if p.suffix.lower() in IMAGE_EXTENSIONS:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                report["skipped"].append(f"{p}: not a readable image")
                if on_item:
                    on_item(str(p), "skipped: not a readable image")
                continue
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            pred = predict_image(loaded, rgb, scale)
            disp_rgb = viz.colorize(pred.disparity)
            files = save_pngs(out, p.stem, disp_rgb, pred, save)
            files.append(viz.save_png(out / f"{p.stem}_side_by_side.png", side_by_side(rgb, disp_rgb, pred)))
            if "depth" in save:
                with atomic_output(out / f"{p.stem}_depth.npy") as tmp:
                    np.save(tmp, pred.depth.astype(np.float16))
                files.append(out / f"{p.stem}_depth.npy")
            report["files"] += len(files)
            report["images"] += 1
            if on_item:
                on_item(str(p), "ok")
            continue
        vdir = out / p.stem
        writer = None
        depths = DepthArray(out / f"{p.stem}_depth.npy") if "depth" in save else None
        colour = ColourRange()
        n = 0
        try:
            for i, rgb, rate, expected in video_frames(p, fps):
                pred = predict_image(loaded, rgb, scale)
                disp_rgb = colour(pred.disparity)
                report["files"] += len(save_pngs(vdir, f"{i:06d}", disp_rgb, pred, save))
                if depths is not None:
                    depths.add(pred.depth)
                side = side_by_side(rgb, disp_rgb, pred, even=True)
                if writer is None:
                    tmp = out / f"{p.stem}_side_by_side.tmp.mp4"
                    writer = av.open(str(tmp), "w")
                    st = writer.add_stream("libx264", rate=int(round(fps or rate)))
                    st.width, st.height, st.pix_fmt = side.shape[1], side.shape[0], "yuv420p"
                    st.options = {"crf": "20"}
                for pkt in st.encode(av.VideoFrame.from_ndarray(side, format="rgb24")):
                    writer.mux(pkt)
                n += 1
                if on_frame:
                    on_frame(p.name, n, expected)
        except (av.error.FFmpegError, SourceError) as e:
            why = str(e) if isinstance(e, SourceError) else f"cannot decode ({e.__class__.__name__}: {e})"
            report["skipped"].append(f"{p}: {why}")
            if on_item:
                on_item(str(p), f"skipped after {n} frames: {why}")
        finally:
            if writer is not None:
                for pkt in st.encode():
                    writer.mux(pkt)
                writer.close()
                atomic_replace(tmp, out / f"{p.stem}_side_by_side.mp4")
                report["files"] += 1
            if depths is not None and depths.close() is not None:
                report["files"] += 1
        if n:
            report["videos"] += 1
            report["frames"] += n
            if on_item:
                on_item(str(p), f"ok: {n} frames")
    return report
