"""The long reconstruction of a video whose windows do not decide (selfcalib.py; docs/method.md 2d): gentle driving turns too
little within any 30-frame window, but several of its swings seen in one reconstruction fix the focal length.

One reconstruction over the video's longest segment, subsampled to at most LONG_IMAGES frames (the cost is bounded
whatever the video's length), from the same FrameStore as the windows (their features and matches are reused), mapped
from both starts with cheap global bundle adjustments (sfm.LONG_BA_ITERATIONS), each ended by the two final
fits (k1 held, k1 free) with their covariance. A start counts when its chosen fit (calib_lens) converged with
sigma_f / f <= MAX_SIGMA_F, its model holds MIN_REGISTERED of the frames, turns by MIN_ROTATION_DEG and fits about as
well as the video's best window (REPROJECTION_RATIO); the video is
determined when one start counts and the other does not contradict it (it counts too and agrees within AGREE, or it
does not count).

A video too short for two windows (its segments too short: a clip of a second or two, or frames a second apart, whose
every big step the motion filter reads as a cut) gets one reconstruction of all its stored frames across segments
(`all_frames`: a cut there is a warp that failed, and the mapping itself tells which frames belong together), judged
by a stricter rule: every start counts, turning by the windows' MIN_ROTATION_DEG, and they agree (`decide_long` with
every_start). Measured on `benchmarks/calibrate.py` (BENCHMARKS.md, "Self-calibration on unseen cameras"; its history: docs/history/camera.md).
"""

from __future__ import annotations

import numpy as np

from camless_wild.camera import calib_lens, sfm

LONG_IMAGES = 200
MIN_SEGMENT = 40  # a shorter longest segment gives no long reconstruction
MIN_ALL_FRAMES = 16  # a video with fewer stored frames gets no reconstruction of all of them (a window's MIN_IMAGES)
MAX_SIGMA_F = 0.015
MIN_REGISTERED = 0.8
MIN_ROTATION_DEG = 3.0
AGREE = 0.02
# a start fits the same features as the windows did: a model right within 3 % had a mean reprojection error 1.05-1.11
# times the best window's (gentle, k1-0.25, KITTI's turn); wrong ones 1.32-1.39 (the bonnet street, +9 and +10 %)
# and 1.74 (UZH, +52 %, determined before this bar) (docs/history/camera.md, "exact matches")
REPROJECTION_RATIO = 1.25
# no long reconstruction where the windows that reconstructed all turn less (measured: the straight street's turn
# 0.1-0.3 degrees, the gentle street's 3.2-5.7; its two long reconstructions cost 53-75 s and did not converge)
GATE_ROTATION_DEG = 1.5
# each frame matched with these next ones (not COLMAP's 1-10, 16, 32, 64, 128): 1,716 pairs of 200 frames, not
# 2,505; matching 27 s instead of 34 on the gentle street (at 122 GF/s), the answer -0.62 % instead of -0.50 %; the
# k1-0.25 street +0.48 % instead of +0.35 % (docs/history/camera.md, "A new process for every mapping")
LONG_OFFSETS = (1, 2, 3, 4, 6, 8, 12, 16, 32)


def long_frames(segments: np.ndarray, max_images: int = LONG_IMAGES) -> list[int]:
    """The frames of the longest segment (a run of equal values; the first of equal length), evenly subsampled to at
    most max_images; [] when it has fewer than MIN_SEGMENT frames."""
    seg = np.asarray(segments)
    if not len(seg):
        return []
    starts = np.r_[0, np.nonzero(np.diff(seg))[0] + 1]
    ends = np.r_[starts[1:], len(seg)]
    k = int(np.argmax(ends - starts))
    a, b = int(starts[k]), int(ends[k])
    if b - a < MIN_SEGMENT:
        return []
    step = int(np.ceil((b - a) / max_images))
    return list(range(a, b, step))[:max_images]


def all_frames(n: int, max_images: int = LONG_IMAGES) -> list[int]:
    """All n stored frames, across segments, evenly subsampled to at most max_images; [] when n < MIN_ALL_FRAMES."""
    if n < MIN_ALL_FRAMES:
        return []
    step = int(np.ceil(n / max_images))
    return list(range(0, n, step))[:max_images]


def start_summary(rec: sfm.Reconstruction, width: int) -> dict:
    """One start's long reconstruction as numbers: both fits, the lens it shows and the fit of that lens."""
    fits = {"pinhole": calib_lens.fit_dict(rec.pinhole, width), "radial": calib_lens.fit_dict(rec.radial, width)}
    lens = calib_lens.lens_of([fits["radial"]])
    return {
        "f_norm_start": rec.start,
        "registered_fraction": rec.registered_fraction,
        "rotation_deg": rec.rotation_deg,
        "axes_deg": list(rec.axes_deg),
        "lens": lens,
        "fit": fits[lens],
        "fits": fits,
        "seconds": rec.seconds,
    }


def why_not(start: dict, min_rotation: float = MIN_ROTATION_DEG, max_reprojection: float | None = None) -> str:
    """'' when a start counts (turning by min_rotation degrees; fitting with a mean reprojection error of at most
    max_reprojection px, if given), else what it lacks."""
    fit = start["fit"]
    if fit is None and start["registered_fraction"] > 0 and start["rotation_deg"] < min_rotation:
        return f"turns {start['rotation_deg']:.1f} degrees"  # not fitted (sfm.map_start's min_rotation)
    if fit is None:
        return "no model"
    if start["registered_fraction"] < MIN_REGISTERED:
        return f"registered {start['registered_fraction']:.0%}"
    if not fit["converged"]:
        return "the final adjustment did not converge"
    if fit["reprojection_px"] is None or fit["reprojection_px"] > sfm.MAX_REPROJECTION_PX:
        return f"reprojection {fit['reprojection_px']} px"
    if max_reprojection is not None and fit["reprojection_px"] > max_reprojection:
        return f"fits worse than the windows: {fit['reprojection_px']:.2f} px against at most {max_reprojection:.2f}"
    if fit["sigma_f"] is None or fit["sigma_f"] > MAX_SIGMA_F:
        sig = "unknown" if fit["sigma_f"] is None else f"{fit['sigma_f']:.1%}"
        return f"sigma_f/f {sig}"
    if start["rotation_deg"] < min_rotation:
        return f"turns {start['rotation_deg']:.1f} degrees"
    return ""


def decide_long(
    starts: list[dict],
    every_start: bool = False,
    min_rotation: float = MIN_ROTATION_DEG,
    best_window_px: float | None = None,
) -> tuple[dict | None, str]:
    """The starts of one long reconstruction -> (the start that decides, '') or (None, why not), by the module's rule
    (every_start: each start must count, turning by min_rotation; best_window_px: the best valid window's mean
    reprojection error, which a start may exceed by REPROJECTION_RATIO at most); marks each start's 'counts' and
    'why_not'."""
    bar = None if best_window_px is None else REPROJECTION_RATIO * best_window_px
    for s in starts:
        s["why_not"] = why_not(s, min_rotation, bar)
        s["counts"] = not s["why_not"]
    counting = [s for s in starts if s["counts"]]
    if not counting or (every_start and len(counting) < len(starts)):
        return None, "; ".join(f"from {s['f_norm_start']} W: {s['why_not']}" for s in starts if s["why_not"])
    f = [s["fit"]["f_norm"] for s in counting]
    if max(f) / min(f) - 1 > AGREE:
        return None, "its starts disagree: f/W " + ", ".join(f"{v:.4f}" for v in f)
    return min(counting, key=lambda s: s["fit"]["reprojection_px"]), ""


def long_can_decide(windows: list[dict]) -> bool:
    """Whether a long reconstruction is worth its cost: some window reconstructed and turns by GATE_ROTATION_DEG, or no
    window reconstructed at all (the windows then say nothing about the rotation)."""
    built = [w for w in windows if w["registered_fraction"] >= MIN_REGISTERED and w["f_norm"] is not None]
    return not built or max(w["rotation_deg"] for w in built) >= GATE_ROTATION_DEG


def reconstruct_long(store, frames: list[int], min_rotation: float = MIN_ROTATION_DEG) -> list[dict]:
    """Map the frames of a FrameStore from every start, store.threads starts at once (each in its own process:
    sfm.map_frames), no final fits where a model turns less than min_rotation (it could not count) -> each start's
    start_summary."""
    rec = sfm.map_frames(
        store,
        frames,
        sfm.STARTS,
        store.threads,
        long=True,
        every_start=True,
        offsets=LONG_OFFSETS,
        min_rotation=min_rotation,
    )
    recs = sorted((rec, *rec.alternatives), key=lambda r: sfm.STARTS.index(r.start))
    return [start_summary(r, store.size[0]) for r in recs]
