"""The camera of one video, self-calibrated from its own frames (docs/method.md 2c): structure from motion on the windows
of the video that turn, and a measured rule for when the answer is determined.

A focal length shows in driving video only through rotation (docs/method.md 2b): forward motion alone is absorbed by depth
and speed, and structure from motion then still returns a confident focal length, a wrong one (on a street without
turns COLMAP ends at f/W 0.27-0.31 for a truth of 0.60, from any start). So:

1. windows (calib_windows.py): within each segment of the stored frames, candidate windows of WINDOW_IMAGES frames taking every
   STRIDE-th frame, starting every CANDIDATE_STEP frames; each is scored by the rotation a cheap two-view estimate
   (ORB matches, essential matrix at a guessed focal length) sees across it, and the best MAX_WINDOWS that do not
   overlap and do not repeat one another's images (a looped clip gave three windows of the same 16 frames, agreeing
   to the last digit) are kept (at most MAX_CANDIDATES are scored: the cost per video is bounded whatever its length);
2. each window is mapped by sfm.map_frames from the video's FrameStore (COLMAP: one camera, focal length free, principal point refined
   at the end), all windows at once in threads. A window taking every STRIDE-th frame that registers too few of
   them (its images turned too far apart to be matched: seen on a strongly turning wide-angle street) is mapped again,
   when the video is undetermined without it and could be determined with it (denser_round_can_determine), on the
   middle WINDOW_IMAGES consecutive frames of its stretch
   (calib_windows.dense). A window that fits more than REPROJECTION_RATIO times worse than the best one is mapped
   once more, from the other start and from the best window's focal length, and replaced if it then fits; this too
   only when the video is undetermined without it (measured: on a determined video it changed no answer beyond the
   bar and cost a second round, 14 s of 30);
3. the rule: a window counts when the largest model registers at least MIN_REGISTERED of its frames, its mean
   reprojection error is within REPROJECTION_RATIO of the best window's, and its own rotations span at least
   MIN_ROTATION_DEG; the video is `determined` when at least two counting windows, and more than half of them, agree
   within AGREE (max / min - 1). f is the median of the agreeing windows.

A video too short for two windows gets one reconstruction of all its stored frames instead, judged by a stricter rule
(calib_long.py). One window's number is never `determined`. An undetermined video has no focal length (f_norm None): its windows'
numbers stay in `windows` for inspection, and the trainer gives it the pooled focal length of the run's determined
videos. The thresholds are measured on `benchmarks/calibrate.py` (BENCHMARKS.md, "Self-calibration on unseen cameras"; its history: docs/history/camera.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from camless_wild.camera import sfm
from camless_wild.camera.calib_lens import fit_dict, lens_estimate
from camless_wild.camera.calib_long import all_frames, long_can_decide, long_frames, reconstruct_long
from camless_wild.camera.calib_rule import (  # noqa: F401 (the rule's names, as selfcalib has always given them)
    AGREE,
    MIN_REGISTERED,
    MIN_ROTATION_DEG,
    REASONS,
    REPROJECTION_RATIO,
    STATUSES,
    VideoCamera,
    _valid,
    agreeing,
    decide,
    denser_round_can_determine,
    from_long,
    judge,
    lens_numbers,
    undetermined,
    worse_fitting,
)
from camless_wild.camera.calib_windows import (
    GUESS_F_NORM,
    MIN_IMAGES,
    Window,
    candidate_windows,
    choose_windows,
    dense,
    gray_frame,
    orb_features,
    repeats,
    thumbnail,
    window_score,
)
from camless_wild.camera.feature_store import FrameStore, sequential_pairs


def self_calibrate(
    jpegs: Callable[[int], bytes],
    segments: np.ndarray,
    size: tuple[int, int],
    threads: int = 2,
    on_window: Callable[[int, int], None] | None = None,
    mask: np.ndarray | None = None,
) -> VideoCamera:
    """The camera of one video from its stored frames: `jpegs(i)` the JPEG bytes of frame i, `segments` [N] the segment
    of each frame, `size` (W, H); mask [H, W] bool: what never moves (static_mask.py), no features taken there.
    on_window(done, total) reports progress. Never raises for a video that cannot be
    calibrated (its status says why); sfm.SfmUnavailable when pycolmap cannot be loaded."""
    camera = _self_calibrate(jpegs, segments, size, threads, on_window, mask)
    camera.static_fraction = 0.0 if mask is None else float(np.mean(mask))
    return camera


def _self_calibrate(jpegs, segments, size, threads, on_window, mask) -> VideoCamera:
    import cv2  # lazy: spares importing cv2

    sfm.load_pycolmap()
    t0 = time.time()
    threads_before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cands = candidate_windows(segments)
        thumbs: dict[int, np.ndarray] = {}

        def same_frames(a: Window, b: Window) -> bool:
            for i in (*a.frames, *b.frames):
                if i not in thumbs:
                    thumbs[i] = thumbnail(jpegs(i))
            return repeats(np.stack([thumbs[i] for i in a.frames]), np.stack([thumbs[i] for i in b.frames]))

        if len(choose_windows(cands, [0.0] * len(cands), 2, same_frames)) < 2:
            n = len(segments)
            short = len(choose_windows(cands, [0.0] * len(cands), 2)) < 2
            why = (
                f"{n} moving frames give {len(cands)} window(s) of {MIN_IMAGES} or more frames in one segment"
                if short
                else f"the {len(cands)} windows of {MIN_IMAGES} or more frames of {n} moving frames show the same "
                "images again (a looped or repeated video)"
            )
            camera = undetermined(f"too few frames: {why}; two independent windows are needed", size, time.time() - t0)
            whole = all_frames(n) if short else []  # a looped video's frames are not two views of the camera
            if not whole:
                return camera
            with FrameStore(jpegs, size, set(whole), threads, mask) as store, sfm.quiet_native_stderr():
                starts = reconstruct_long(store, whole, MIN_ROTATION_DEG)
            return from_long(camera, starts, whole, size, time.time() - t0, whole=True)
        cache: dict[int, tuple] = {}

        def features(i: int) -> tuple:
            if i not in cache:
                cache[i] = orb_features(gray_frame(jpegs(i)), static=mask)
            return cache[i]

        # on every thread (OpenCV leaves the GIL; each estimate seeds its own thread's RNG): 5 s of UZH's 70 on one
        with ThreadPoolExecutor(max(1, threads)) as pool:
            scores = list(pool.map(lambda c: window_score(features, c, size, GUESS_F_NORM * size[0]), cands))
        cache.clear()
        chosen = choose_windows(cands, scores, same_frames=same_frames)
        thumbs.clear()

        score_of = {c: float(s) for c, s in zip(cands, scores)}

        def run(win: Window, starts: tuple[float, ...] = sfm.STARTS, speculate: bool = False) -> dict:
            rec = sfm.map_frames(store, list(win.frames), starts, 1, speculate=speculate)
            w = size[0]
            fits = {"pinhole": fit_dict(rec.pinhole, w), "radial": fit_dict(rec.radial, w)}
            return {
                "frames": list(win.span),
                "stride": win.frames[1] - win.frames[0],
                "images": len(win.frames),
                "score_deg": score_of[win],
                "rotation_deg": rec.rotation_deg,
                "axes_deg": list(rec.axes_deg),
                "registered_fraction": rec.registered_fraction,
                "f_norm_start": rec.start,
                "fits": fits,
                "starts": [r.as_dict() for r in (rec, *rec.alternatives)],
                "seconds": rec.seconds,
                **lens_numbers(fits, "pinhole"),
            }

        longf = long_frames(segments)
        frames = {i for win in chosen for i in range(*win.span)} | set(longf)
        # with 2 or more threads every window at once, one thread each (each is single-threaded for determinism; on 2
        # cores 3 windows take about 1.5 windows' time); their features and matches first, on every thread
        with (
            FrameStore(jpegs, size, frames, threads, mask) as store,
            sfm.quiet_native_stderr(),
            ThreadPoolExecutor(len(chosen) if threads >= 2 else 1) as pool,
        ):
            store.match([p for win in chosen for p in sequential_pairs(list(win.frames))])
            windows = list(pool.map(run, chosen))
            sparse = [i for i, w in enumerate(windows) if not _valid(w) and w["stride"] > 1]
            # only where it can change the answer (measured: the gentle and straight streets paid 14-20 s for it)
            if sparse and not judge(windows, size).determined and denser_round_can_determine(windows, sparse):
                denser = [dense(chosen[i]) for i in sparse]
                score_of.update({d: score_of[chosen[i]] for i, d in zip(sparse, denser)})
                store.match([p for d in denser for p in sequential_pairs(list(d.frames))])
                # a lone window maps its second start at once on the idle core (UZH: 9.5 s, then 19 s one after the other)
                alone = len(denser) < threads
                for i, d, w in zip(sparse, denser, pool.map(lambda d: run(d, speculate=alone), denser)):
                    chosen[i] = d
                    windows[i] = {**w, "denser_than": windows[i]}
            # a window that fits much worse than the best one settled in another basin of the focal length (seen: f/W
            # 0.25 at 0.95 px beside 0.62 at 0.44 px; the same window started at 0.9 W: 0.61 at 0.45 px, started at 0.62 W
            # or 0.7 W: 0.25 again): it is mapped again from the other starts, then from the best window's focal length,
            # and replaced by the first that fits as well as the rule asks; its own answer may still disagree
            lens = judge(windows, size).lens
            again = worse_fitting(windows)
            if again and not judge(windows, size).determined:  # a determined video keeps its answer and time
                best = min((w for w in windows if _valid(w)), key=lambda w: w["reprojection_px"])
                bar = REPROJECTION_RATIO * best["reprojection_px"]
                tries = [
                    (i, start)
                    for i in again
                    for start in dict.fromkeys([*sfm.STARTS, best["f_norm"]])
                    if start != windows[i]["f_norm_start"]
                ]
                redo = [
                    {**w, **lens_numbers(w["fits"], lens)}
                    for w in pool.map(lambda t: run(chosen[t[0]], (t[1],)), tries)
                ]
                for i in again:
                    fits = [w for (j, _), w in zip(tries, redo) if j == i and _valid(w) and w["reprojection_px"] <= bar]
                    if fits:  # the first start, in order, that fits
                        windows[i] = {**fits[0], "restarted_from": fits[0]["f_norm_start"], "first_try": windows[i]}
            if on_window:
                on_window(len(windows), len(chosen))
            camera = judge(windows, size, time.time() - t0)
            if camera.determined or not longf or not long_can_decide(windows):
                return camera
            # the windows do not decide: one long reconstruction over the longest segment (calib_long), on the frames
            # undistorted with the lens the windows show (calib_lens), if they show one
            bend = lens_estimate([w["fits"]["radial"] for w in windows if w["registered_fraction"] >= MIN_REGISTERED])
            if bend is None:
                starts = reconstruct_long(store, longf)
            else:  # the same features, their keypoints undistorted (extracting the undistorted frames cost 11 s of 100)
                f_norm, k1, pp = bend
                with store.undistorted(longf, f_norm * size[0], pp, k1) as ustore:
                    starts = reconstruct_long(ustore, longf)
        return from_long(camera, starts, longf, size, time.time() - t0, bend)
    finally:
        cv2.setNumThreads(threads_before)
