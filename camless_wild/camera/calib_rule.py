"""The rules that turn a video's reconstructions into its camera (selfcalib.py runs them): the windows' determinacy
rule (`decide`), the lens they are judged on (`judge`, calib_lens.py), and the long reconstruction's answer
(`from_long`, calib_long.py); the VideoCamera that shards, manifests and `camless calibrate --json` carry."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from camless_wild.camera import sfm
from camless_wild.camera.calib_lens import lens_of, principal_point
from camless_wild.camera.calib_long import decide_long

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
    decided_by: str = ""  # "windows", "long reconstruction" or "whole-video reconstruction" (determined videos)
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


def from_long(
    windows_camera: VideoCamera,
    starts: list[dict],
    frames: list[int],
    size,
    seconds: float,
    bend=None,
    whole: bool = False,
) -> VideoCamera:
    """The video's camera from its long reconstruction's starts (calib_long.decide_long) where the windows did not
    decide; undetermined with both reasons otherwise. bend: the (f/W, k1, principal point) of the windows whose frames
    the long reconstruction saw undistorted; its own k1 is then what remained of the bend. whole: the reconstruction of
    all frames of a video too short for windows (calib_long.all_frames), judged by the stricter rule: every start
    counts, turning by MIN_ROTATION_DEG as a window must."""
    c = windows_camera
    fits = [w["reprojection_px"] for w in c.windows if _valid(w) and w.get("reprojection_px") is not None]
    best = min(fits, default=None)
    if whole:
        chosen, why = decide_long(starts, every_start=True, min_rotation=MIN_ROTATION_DEG, best_window_px=best)
    else:
        chosen, why = decide_long(starts, best_window_px=best)
    for s in starts:
        s["of"] = "all frames" if whole else "the longest segment"
    if bend is not None:
        for s in starts:
            s["undistorted_with"] = {"f_norm": bend[0], "k1": bend[1], "principal_point": bend[2]}
    if chosen is None:
        what = "one reconstruction of all" if whole else "one long reconstruction of"
        reason = f"{c.reason}; {what} {len(frames)} frames ({frames[0]}-{frames[-1]}) does not decide: {why}"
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
        decided_by="whole-video reconstruction" if whole else "long reconstruction",
        long=starts,
    )
