"""`camless predict`: depth and uncertainty for images, folders and videos, at the input resolution."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from camless_wild import viz
from camless_wild.data.frames import image_to_tensor
from camless_wild.data.video import VIDEO_EXTENSIONS
from camless_wild.errors import DataError, SourceError
from camless_wild.inference import LoadedModel, scaled_disparity
from camless_wild.io import atomic_output, atomic_replace

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"}


@dataclass
class Prediction:
    disparity: np.ndarray  # [H, W] at the input resolution, 1/depth (relative)
    uncertainty: np.ndarray | None
    depth: np.ndarray  # relative depth (times --scale when given)


def windows(length: int, size: int) -> list[int]:
    """Start offsets of crops of `size` that cover [0, length) (centre first when one suffices)."""
    if length <= size:
        return [0]
    n = math.ceil(length / size)
    return [int(round(i * (length - size) / (n - 1))) for i in range(n)]


@torch.no_grad()
def predict_image(loaded: LoadedModel, rgb: np.ndarray, scale: float = 1.0) -> Prediction:
    """Like training: resize to the train width keeping the aspect ratio, crop(s) of the train height covering the image
    (averaged where they overlap), then back to the input resolution."""
    w, h = loaded.size
    H0, W0 = rgb.shape[:2]
    rh = max(h, int(round(H0 * w / W0)))
    resized = cv2.resize(rgb, (w, rh), interpolation=cv2.INTER_AREA if w < W0 else cv2.INTER_LINEAR)
    starts = windows(rh, h)
    x = torch.stack([image_to_tensor(resized[s : s + h]) for s in starts])
    out = loaded.model.depth(x.to(loaded.device))
    opts = loaded.model.options
    disp = scaled_disparity(out["disp"][0], opts.min_depth, opts.max_depth)[:, 0].cpu().numpy()
    unc = out["uncertainty"][0][:, 0].cpu().numpy() if out["uncertainty"] is not None else None
    acc = np.zeros((rh, w), np.float64)
    acc_u = np.zeros((rh, w), np.float64)
    cnt = np.zeros((rh, 1), np.float64)
    for i, s in enumerate(starts):
        acc[s : s + h] += disp[i]
        if unc is not None:
            acc_u[s : s + h] += unc[i]
        cnt[s : s + h] += 1
    d = cv2.resize((acc / cnt).astype(np.float32), (W0, H0), interpolation=cv2.INTER_LINEAR)
    u = (
        cv2.resize((acc_u / cnt).astype(np.float32), (W0, H0), interpolation=cv2.INTER_LINEAR)
        if unc is not None
        else None
    )
    return Prediction(d, u, (scale / d).astype(np.float32))


def expand_inputs(inputs: list[str]) -> list[Path]:
    out: list[Path] = []
    for a in inputs:
        p = Path(a)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_EXTENSIONS | VIDEO_EXTENSIONS)
        elif p.is_file():
            out.append(p)
        else:
            raise DataError(f"input {p} does not exist")
    if not out:
        raise DataError(f"no images or videos in {' '.join(inputs)}")
    return out


def save_prediction(out: Path, stem: str, rgb: np.ndarray, pred: Prediction) -> list[Path]:
    files = [viz.save_png(out / f"{stem}_disp.png", viz.colorize(pred.disparity))]
    if pred.uncertainty is not None:
        files.append(viz.save_png(out / f"{stem}_uncertainty.png", viz.gray(pred.uncertainty)))
    with atomic_output(out / f"{stem}_depth.npy") as tmp:
        np.save(tmp, pred.depth)
    files.append(out / f"{stem}_depth.npy")
    return files


def video_frames(path: Path, fps: float | None) -> Iterator[tuple[int, np.ndarray, float]]:
    """(source frame index, RGB frame at the source size, frame rate) for every frame, or the first at each 1/fps tick."""
    from camless_wild.data.frames import plan_direct
    from camless_wild.data.video import DecodeStats, iter_subsampled, probe

    info = probe(path)
    plan = plan_direct(info.width, info.height, info.width, info.height)
    for _, i, bgr in iter_subsampled(path, fps or 0.0, plan, DecodeStats(), info.rotation):
        yield i, np.ascontiguousarray(bgr[..., ::-1]), info.fps or 25.0


def predict(
    loaded: LoadedModel,
    inputs: list[str],
    out: Path,
    scale: float = 1.0,
    fps: float | None = None,
    on_item: Callable[[str, str], None] | None = None,
) -> dict:
    """Every input -> files in out/; a file that cannot be read is reported and skipped."""
    import av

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
            report["files"] += len(save_prediction(out, p.stem, rgb, predict_image(loaded, rgb, scale)))
            report["images"] += 1
            if on_item:
                on_item(str(p), "ok")
            continue
        vdir = out / p.stem
        writer = None
        n = 0
        try:
            for i, rgb, rate in video_frames(p, fps):
                pred = predict_image(loaded, rgb, scale)
                report["files"] += len(save_prediction(vdir, f"{i:06d}", rgb, pred))
                side = np.concatenate([rgb, viz.colorize(pred.disparity)], 1)
                side = side[: side.shape[0] // 2 * 2, : side.shape[1] // 2 * 2]
                if writer is None:
                    tmp = out / f"{p.stem}_side_by_side.tmp.mp4"
                    writer = av.open(str(tmp), "w")
                    st = writer.add_stream("libx264", rate=int(round(fps or rate)))
                    st.width, st.height, st.pix_fmt = side.shape[1], side.shape[0], "yuv420p"
                    st.options = {"crf": "20"}
                for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(side), format="rgb24")):
                    writer.mux(pkt)
                n += 1
        except (av.error.FFmpegError, SourceError) as e:
            report["skipped"].append(f"{p}: cannot decode ({e.__class__.__name__})")
            if on_item:
                on_item(str(p), f"skipped after {n} frames: cannot decode")
        finally:
            if writer is not None:
                for pkt in st.encode():
                    writer.mux(pkt)
                writer.close()
                atomic_replace(tmp, out / f"{p.stem}_side_by_side.mp4")
        if n:
            report["videos"] += 1
            report["frames"] += n
            if on_item:
                on_item(str(p), f"ok: {n} frames")
    return report
