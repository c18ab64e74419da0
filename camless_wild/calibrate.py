"""The camera of a video nobody calibrated: the camera net's K over frame pairs, mapped back to the original frames, and
optionally (`fit`) a test-time self-calibration by bundle adjustment of feature tracks (selfcalib.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from camless_wild.data.frames import plan_cover_crop
from camless_wild.data.video import DecodeStats, iter_subsampled, probe
from camless_wild.errors import DataError
from camless_wild.inference import LoadedModel, describe, intrinsics_summary, predict_pairs


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """'fx/W,fy/H,cx/W,cy/H' -> four floats; ConfigError otherwise."""
    from camless_wild.errors import ConfigError

    try:
        ref = tuple(float(v) for v in text.split(","))
    except ValueError:
        ref = ()
    if len(ref) != 4:
        raise ConfigError(f"--reference must be four numbers fx/W,fy/H,cx/W,cy/H, not '{text}'")
    return ref  # type: ignore[return-value]


def crop_to_source(
    k: np.ndarray, src_size: tuple[int, int], scale: tuple[float, float], crop: tuple[int, int, int, int]
) -> np.ndarray:
    """Normalised K of the stored crop [N,4] -> normalised K of the original frame (the inverse of geometry.adjust_intrinsics,
    pixel centres at integers: u_src = (u + x0 + 1/2) / s - 1/2)."""
    w0, h0 = src_size
    sx, sy = scale
    x0, y0, w, h = crop
    fx, fy, cx, cy = k[:, 0] * w, k[:, 1] * h, k[:, 2] * w, k[:, 3] * h
    return np.stack(
        [fx / sx / w0, fy / sy / h0, ((cx + x0 + 0.5) / sx - 0.5) / w0, ((cy + y0 + 0.5) / sy - 0.5) / h0], 1
    )


def calibrate_video(
    loaded: LoadedModel,
    video: Path,
    fps: float | None = None,
    max_pairs: int = 2000,
    reference: tuple[float, float, float, float] | None = None,
    fit: bool = False,
) -> dict:
    """Frames resized to cover the train size and centre-cropped (any aspect), K per consecutive pair, back to the original."""
    from camless_wild.errors import SourceError

    video = Path(video)
    if not video.is_file():
        raise DataError(f"video {video} does not exist")
    w, h = loaded.size
    try:
        info = probe(video)
    except SourceError as e:
        raise DataError(str(e)) from None
    plan = plan_cover_crop(info.width, info.height, w, h)
    stats = DecodeStats()
    rate = fps or 10.0
    frames = []
    for _, _, bgr in iter_subsampled(video, rate, plan, stats, info.rotation):
        frames.append(bgr[..., ::-1].copy())
        if len(frames) > max_pairs:
            break
    if len(frames) < 2:
        raise DataError(f"{video.name} gives fewer than 2 frames at {rate:g} fps; nothing to calibrate")
    _, k_crop = predict_pairs(loaded, frames)
    k_src = crop_to_source(k_crop, (info.width, info.height), plan.scale, plan.crop)
    norm = intrinsics_summary(k_src, reference)
    pix = {}
    for j, (name, size) in enumerate(
        (("fx", info.width), ("fy", info.height), ("cx", info.width), ("cy", info.height))
    ):
        pix[name] = {"mean": float(k_src[:, j].mean() * size), "std": float(k_src[:, j].std() * size)}
    out = {
        "video": str(video),
        "source_size": [info.width, info.height],
        "crop": list(plan.crop),
        "resize_scale": list(plan.scale),
        "n_pairs": int(len(k_src)),
        "fps": rate,
        "normalized": norm,
        "pixels": pix,
        "crop_normalized": intrinsics_summary(k_crop, None),
        **describe(loaded),
    }
    if fit:  # the test-time fit tracks features on the whole frame, at up to 640 pixels wide
        from camless_wild.data.frames import CropPlan
        from camless_wild.selfcalib import self_calibrate

        bw = min(640, info.width)
        bh = int(round(info.height * bw / info.width))
        whole = CropPlan(info.width, info.height, bw, bh, 0, 0, bw, bh)
        full = [
            bgr[..., ::-1].copy() for _, _, bgr in iter_subsampled(video, rate, whole, DecodeStats(), info.rotation)
        ][: max_pairs + 1]
        sc = self_calibrate(full)
        f = sc["f_norm"]
        sc["normalized"] = {"fx": f, "fy": f * info.width / info.height, "cx": 0.5, "cy": 0.5}
        sc["pixels"] = {"fx": f * info.width, "fy": f * info.width, "cx": info.width / 2, "cy": info.height / 2}
        if reference is not None:
            sc["fx_rel_error"] = f / reference[0] - 1
        out["fit"] = sc
    return out
