"""The camera of one video, self-calibrated from its own frames (METHOD.md 2c): structure from motion on the windows
of the video that turn, and a measured rule for when the answer is determined.

A focal length shows in driving video only through rotation (METHOD.md 2b): forward motion alone is absorbed by depth
and speed, and structure from motion then still returns a confident focal length, a wrong one (on a street without
turns COLMAP ends at f/W 0.27-0.31 for a truth of 0.60, from any start). So:

1. windows (calib_windows.py): within each segment of the stored frames, candidate windows of WINDOW_IMAGES frames taking every
   STRIDE-th frame, starting every CANDIDATE_STEP frames; each is scored by the rotation a cheap two-view estimate
   (ORB matches, essential matrix at a guessed focal length) sees across it, and the best MAX_WINDOWS that do not
   overlap and do not repeat one another's images (a looped clip gave three windows of the same 16 frames, agreeing
   to the last digit) are kept (at most MAX_CANDIDATES are scored: the cost per video is bounded whatever its length);
2. each window is reconstructed by sfm.reconstruct (COLMAP: one camera, focal length free, principal point refined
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

One window's number is never `determined`. An undetermined video has no focal length (f_norm None): its windows'
numbers stay in `windows` for inspection, and the trainer gives it the pooled focal length of the run's determined
videos. The thresholds are measured on `benchmarks/calibrate.py` (BENCHMARKS.md, "Self-calibration").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from camless_wild import sfm
from camless_wild.calib_lens import fit_dict, lens_estimate, lens_of, principal_point
from camless_wild.calib_long import decide_long, long_can_decide, long_frames, reconstruct_long
from camless_wild.calib_windows import (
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
from camless_wild.feature_store import FrameStore, sequential_pairs

MIN_REGISTERED = sfm.MIN_REGISTERED
MIN_ROTATION_DEG = 8.0  # measured: windows turning 5-6 degrees were 4.5-5 % off, 12-14 degrees within 3.4 %
AGREE = 0.05  # measured: windows that turn 12-25 degrees scatter up to +-3.4 % around the truth
REPROJECTION_RATIO = 1.4  # a window fits poorly when its mean reprojection error exceeds the best window's by this

STATUSES = ("determined", "undetermined")
REASONS = ("too few frames", "reconstruction failed", "no turn", "windows disagree", "unusable video")


@dataclass
class VideoCamera:
    """A video's self-calibrated camera, in pixels of the frames it was found from (square pixels, centred principal
    point); `as_dict` is what shards, manifests and `camless calibrate --json` carry."""

    status: str
    reason: str  # "" when determined, else one of REASONS, ': ' and the detail
    size: tuple[int, int]  # (W, H) of the frames
    f_px: float | None = None
    f_norm: float | None = None  # f / W
    f_norm_spread: float | None = (
        None  # max - min of f / W over the agreeing windows (over all counting windows if none)
    )
    n_windows: int = 0  # reconstructed
    n_agreeing: int = 0
    seconds: float = 0.0
    windows: list[dict] = field(default_factory=list)
    engine: str = ""
    lens: str = "pinhole"  # or "radial": k1 below (calib_lens.lens_of); the numbers above are that lens's fits
    k1: float = 0.0  # lens.py's radial coefficient in the normalised coordinates of the frames (0 for a pinhole)
    principal_point: list[float] | None = None  # (cx, cy) in pixels of the frames, geometry.py's convention
    principal_point_from: str = "centre"  # "refined" (its reconstructions agree on it) or "centre"
    decided_by: str = ""  # "windows" or "long reconstruction" (determined videos)
    long: list[dict] | None = None  # the long reconstruction's starts (calib_long), when one was made
    static_fraction: float = 0.0  # the share of the frame that never moves (static_mask.py), kept out

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"camera status must be one of {STATUSES}, not {self.status!r}")

    @property
    def determined(self) -> bool:
        return self.status == "determined"

    def as_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        return d

    @staticmethod
    def from_dict(d: dict) -> VideoCamera:
        known = {k: d[k] for k in VideoCamera.__dataclass_fields__ if k in d}
        known["size"] = tuple(known.get("size", (0, 0)))
        return VideoCamera(**known)


def undetermined(reason: str, size: tuple[int, int], seconds: float = 0.0, **kw) -> VideoCamera:
    return VideoCamera("undetermined", reason, tuple(size), seconds=seconds, engine=_engine(), **kw)


def _engine() -> str:
    v = sfm.version()
    return f"pycolmap {v}" if v else "pycolmap (missing)"


# -- the rule --------------------------------------------------------------------------------------------------------


def agreeing(f: Sequence[float], tol: float = AGREE) -> list[int]:
    """Indices of the largest set of values within max / min - 1 <= tol of each other (ties: the one with the smallest
    range, then the earliest)."""
    order = np.argsort(f, kind="stable")
    v = np.asarray(f, float)[order]
    best: tuple[int, float, int] | None = None  # (-size, range, start)
    for i in range(len(v)):
        j = i
        while j + 1 < len(v) and v[j + 1] / v[i] - 1 <= tol:
            j += 1
        key = (-(j - i + 1), v[j] / v[i] - 1, i)
        if best is None or key < best:
            best = key
    if best is None:
        return []
    size, _, start = -best[0], best[1], best[2]
    return sorted(int(x) for x in order[start : start + size])


def _valid(x: dict) -> bool:
    return x["f_norm"] is not None and x["registered_fraction"] >= MIN_REGISTERED


def worse_fitting(windows: list[dict]) -> list[int]:
    """The valid windows whose mean reprojection error is over REPROJECTION_RATIO times the best valid window's."""
    valid = [x for x in windows if _valid(x)]
    if len(valid) < 2:
        return []
    best = min(x["reprojection_px"] for x in valid)
    return [i for i, x in enumerate(windows) if _valid(x) and x["reprojection_px"] > REPROJECTION_RATIO * best]


def denser_round_can_determine(windows: list[dict], sparse: Sequence[int]) -> bool:
    """Whether mapping the sparse windows (indices) again on consecutive frames can make the video determined: two or
    more windows that count or may count after it (a valid window turning by MIN_ROTATION_DEG, or a sparse window whose
    two-view score sees at least half of that; measured: windows turning 14 degrees scored 7.6 and more, the straight
    street's windows 1.3-2.4)."""
    turning = sum(_valid(x) and x["rotation_deg"] >= MIN_ROTATION_DEG for x in windows)
    hopeful = sum(windows[i]["score_deg"] >= MIN_ROTATION_DEG / 2 for i in sparse)
    return turning + hopeful >= 2


def decide(windows: list[dict], size: tuple[int, int], seconds: float) -> VideoCamera:
    """Windows (dicts with 'f_norm', 'rotation_deg', 'registered_fraction', 'reprojection_px') -> the video's camera by
    the rule of the module docstring; marks each window's 'counts' and 'agrees'."""
    w = size[0]
    built = [x for x in windows if _valid(x)]
    best_fit = min((x["reprojection_px"] for x in built), default=0.0)
    fits = [x for x in built if x["reprojection_px"] <= REPROJECTION_RATIO * best_fit]
    turning = [x for x in fits if x["rotation_deg"] >= MIN_ROTATION_DEG]
    counting = {id(x) for x in turning}
    for x in windows:
        x["counts"] = id(x) in counting
        x["agrees"] = False
    common = dict(n_windows=len(windows), windows=windows)
    if len(built) < 2:
        return undetermined(
            f"reconstruction failed: {len(built)} of {len(windows)} windows reconstructed "
            f"(a window needs {MIN_REGISTERED:.0%} of its frames in one model)",
            size,
            seconds,
            **common,
        )
    if len(turning) < 2 and sum(x["rotation_deg"] >= MIN_ROTATION_DEG for x in built) < 2:
        rot = ", ".join(f"{x['rotation_deg']:.1f}" for x in built)
        return undetermined(
            f"no turn: {len(turning)} of {len(built)} reconstructed windows turn by {MIN_ROTATION_DEG:g} degrees or "
            f"more (they turn {rot}); the focal length shows only through rotation",
            size,
            seconds,
            **common,
        )
    if len(turning) < 2:
        return undetermined(
            f"windows disagree: {len(built) - len(fits)} of {len(built)} reconstructed windows fit "
            f"{REPROJECTION_RATIO:g} times worse than the best one (mean reprojection "
            + ", ".join(f"{x['reprojection_px']:.2f}" for x in built)
            + " px), too few turning windows remain",
            size,
            seconds,
            **common,
        )
    f = [x["f_norm"] for x in turning]
    agree = agreeing(f)
    spread_of = agree if len(agree) >= 2 else range(len(f))
    spread = float(max(f[i] for i in spread_of) - min(f[i] for i in spread_of))
    if len(agree) < 2 or 2 * len(agree) <= len(turning):
        vals = ", ".join(f"{v:.3f}" for v in f)
        return undetermined(
            f"windows disagree: f/W {vals} (need two or more, and most of them, within {AGREE:.0%})",
            size,
            seconds,
            f_norm_spread=spread,
            **common,
        )
    for i in agree:
        turning[i]["agrees"] = True
    fn = float(np.median([f[i] for i in agree]))
    return VideoCamera(
        "determined",
        "",
        tuple(size),
        f_px=fn * w,
        f_norm=fn,
        f_norm_spread=spread,
        n_windows=len(windows),
        n_agreeing=len(agree),
        seconds=seconds,
        windows=windows,
        engine=_engine(),
    )


def lens_numbers(fits: dict, lens: str) -> dict:
    """The numbers a window is judged on, from the fit of the given lens ('pinhole' or 'radial'): f_norm (None when the
    fit is missing or does not fit within sfm.MAX_REPROJECTION_PX), reprojection_px, principal_point, k1."""
    fit = fits.get(lens)
    rep = None if fit is None else fit["reprojection_px"]
    ok = rep is not None and 0 <= rep <= sfm.MAX_REPROJECTION_PX and np.isfinite(fit["f_norm"])
    return {
        "lens": lens,
        "f_norm": fit["f_norm"] if ok else None,
        "reprojection_px": rep if ok else None,
        "principal_point": None if fit is None else fit["principal_point"],
        "k1": None if fit is None else fit["k1"],
    }


def judge(windows: list[dict], size: tuple[int, int], seconds: float = 0.0) -> VideoCamera:
    """The lens the windows show (calib_lens.lens_of over the radial fits of the windows that registered enough),
    each window's numbers set from it (in place), then `decide`; a determined camera gets the agreeing windows' median
    k1 (radial) and their principal point where they agree on it."""
    radial = [w["fits"]["radial"] for w in windows if w["registered_fraction"] >= MIN_REGISTERED]
    lens = lens_of(radial)
    for w in windows:
        w.update(lens_numbers(w["fits"], lens))
    camera = decide(windows, size, seconds)
    camera.lens = lens
    if camera.determined:
        agree = [w for w in windows if w.get("agrees")]
        camera.k1 = float(np.median([w["k1"] for w in agree])) if lens == "radial" else 0.0
        camera.principal_point, camera.principal_point_from = principal_point([w["fits"][lens] for w in agree], size)
        camera.decided_by = "windows"
    return camera


def undistorted(jpegs: Callable[[int], bytes], mask, size, f_norm: float, k1: float, pp: list[float]):
    """(jpegs(i) of the frames undistorted to the pinhole of focal f_norm * W and principal point pp (lens.py), the
    mask undistorted alike)."""
    from camless_wild.data.frames import decode_jpeg, encode_jpeg
    from camless_wild.lens import undistort_image, undistortion_maps

    maps = undistortion_maps(size, f_norm * size[0], pp[0], pp[1], k1)

    def jpeg(i: int) -> bytes:
        return encode_jpeg(undistort_image(decode_jpeg(jpegs(i), rgb=False), maps)).tobytes()

    m = None if mask is None else undistort_image(mask.astype(np.uint8), maps, 0).astype(bool)  # 0: nearest
    return jpeg, m


def from_long(
    windows_camera: VideoCamera, starts: list[dict], frames: list[int], size, seconds: float, bend=None
) -> VideoCamera:
    """The video's camera from its long reconstruction's starts (calib_long.decide_long) where the windows did not
    decide; undetermined with both reasons otherwise. bend: the (f/W, k1, principal point) of the windows whose frames
    the long reconstruction saw undistorted; its own k1 is then what remained of the bend."""
    chosen, why = decide_long(starts)
    c = windows_camera
    if bend is not None:
        for s in starts:
            s["undistorted_with"] = {"f_norm": bend[0], "k1": bend[1], "principal_point": bend[2]}
    if chosen is None:
        reason = f"{c.reason}; one long reconstruction of {len(frames)} frames ({frames[0]}-{frames[-1]}) does not decide: {why}"
        return replace(c, reason=reason, seconds=seconds, long=starts)
    fit = chosen["fit"]
    pp, pp_from = principal_point([s["fit"] for s in starts if s["counts"]], size)
    if len([s for s in starts if s["counts"]]) < 2 and fit.get("pp_refined"):
        pp, pp_from = list(fit["principal_point"]), "refined"
    return replace(
        c,
        status="determined",
        reason="",
        f_px=fit["f_norm"] * size[0],
        f_norm=fit["f_norm"],
        f_norm_spread=float(np.ptp([s["fit"]["f_norm"] for s in starts if s["counts"]])),
        seconds=seconds,
        lens="radial" if bend is not None else chosen["lens"],
        k1=(0.0 if bend is None else bend[1]) + (float(fit["k1"]) if chosen["lens"] == "radial" else 0.0),
        principal_point=pp,
        principal_point_from=pp_from,
        decided_by="long reconstruction",
        long=starts,
    )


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
    import cv2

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
            why = (
                f"{n} moving frames give {len(cands)} window(s) of {MIN_IMAGES} or more frames in one segment"
                if len(choose_windows(cands, [0.0] * len(cands), 2)) < 2
                else f"the {len(cands)} windows of {MIN_IMAGES} or more frames of {n} moving frames show the same "
                "images again (a looped or repeated video)"
            )
            return undetermined(
                f"too few frames: {why}; two independent windows are needed",
                size,
                time.time() - t0,
            )
        cache: dict[int, tuple] = {}

        def features(i: int) -> tuple:
            if i not in cache:
                cache[i] = orb_features(gray_frame(jpegs(i)), static=mask)
            return cache[i]

        scores = [window_score(features, c, size, GUESS_F_NORM * size[0]) for c in cands]
        cache.clear()
        chosen = choose_windows(cands, scores, same_frames=same_frames)
        thumbs.clear()

        score_of = {c: float(s) for c, s in zip(cands, scores)}

        def run(win: Window, starts: tuple[float, ...] = sfm.STARTS) -> dict:
            rec = sfm.map_frames(store, list(win.frames), starts, 1)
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

        from concurrent.futures import ThreadPoolExecutor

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
                for i, d, w in zip(sparse, denser, pool.map(run, denser)):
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
        if bend is not None:
            jpeg_u, mask_u = undistorted(jpegs, mask, size, *bend)
            with sfm.quiet_native_stderr(), FrameStore(jpeg_u, size, longf, threads, mask_u) as ustore:
                starts = reconstruct_long(ustore, longf)
        return from_long(camera, starts, longf, size, time.time() - t0, bend)
    finally:
        cv2.setNumThreads(threads_before)
