"""The camera of every video a run trains on (docs/method.md 2c): its self-calibration from the shard, the pooled focal length
for a video whose camera is undetermined, or one f/W for all (--focal); saved as RUN/cameras.json (run_folder.py),
which evaluation, calibrate and predict read.

K is normalised to the stored frames (fx/W, fy/H, cx/W, cy/H): square pixels, so fy/H = f_norm * W / H, and the
principal point where the self-calibration's reconstructions agreed on it, else at the image centre, (W - 1) / 2 with
pixel centres at integers (geometry's convention; COLMAP's W / 2 with centres at half-integers is the same point). The
trainer's resize to the training size adjusts it with the stretch. A video whose lens bends (k1, lens.py) is trained on
its frames undistorted to the pinhole of the same K (datasets.ShardTriplets), so the warp stays a pinhole's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from camless_wild.errors import ConfigError, DataError

FOUND_BY = ("self-calibration", "pooled", "focal", "given")  # how a video's K was found


@dataclass(frozen=True)
class VideoInput:
    """What a shard says about its video's camera."""

    dataset: str
    video: str  # the shard's name (one shard per video, drive or street)
    size: tuple[int, int]  # stored frames (W, H)
    camera: dict | None  # the shard's self-calibration (selfcalib.VideoCamera.as_dict), None before schema 2
    metadata_K: tuple[float, float, float, float] | None = None  # KITTI's calibration / the synthetic truth
    source: str = ""  # the shard's source: the video's path or URL, the KITTI drive
    metadata_k1: float = 0.0  # the synthetic lens's truth beside metadata_K


@dataclass
class VideoK:
    dataset: str
    video: str
    size: tuple[int, int]
    K_norm: tuple[float, float, float, float]  # normalised to the stored frames
    found_by: str  # one of FOUND_BY
    status: str = ""  # the self-calibration's status and reason, windows agreeing/reconstructed
    reason: str = ""
    windows: str = ""  # agreeing/reconstructed
    f_norm_calibrated: float | None = None
    f_norm_spread: float | None = None  # the self-calibration's (selfcalib.VideoCamera), whatever K the run used
    calib_seconds: float | None = None
    calib_windows: list = field(default_factory=list)  # the self-calibration's windows, as `camless calibrate` gives
    source_video: str = ""
    refined_scale: float | None = None  # --refine-focal: K_norm's fx, fy are the assigned ones times this
    k1: float = 0.0  # the lens (lens.py) the self-calibration found; the trainer undistorts the video's frames with it
    principal_point_from: str = "centre"  # refined: the self-calibration's reconstructions agreed on it

    @property
    def f_norm(self) -> float:
        return self.K_norm[0]


@dataclass
class RunCameras:
    mode: str  # video | given
    videos: list[VideoK]
    focal: float | None = None
    pooled_f_norm: float | None = None
    pooled_from: list[str] = field(default_factory=list)  # the determined videos the pooled value is the median of

    def K_of(self, dataset: str, video: str) -> tuple[float, float, float, float]:
        return self.videos[self.index_of(dataset, video)].K_norm

    def index_of(self, dataset: str, video: str) -> int:
        for i, v in enumerate(self.videos):
            if v.dataset == dataset and v.video == video:
                return i
        raise KeyError(f"{dataset}/{video}")

    def refined(self, scales: list[float]) -> RunCameras:
        """These cameras with each video's fx and fy times its refinement scale (train/focal_refinement.py)."""
        videos = [
            replace(v, K_norm=(v.K_norm[0] * s, v.K_norm[1] * s, *v.K_norm[2:]), refined_scale=float(s))
            for v, s in zip(self.videos, scales)
        ]
        return replace(self, videos=videos)

    def find(self, video: str) -> VideoK | None:
        """The run's video of this name (its file name, path or URL, or its shard's name), None if the run did not
        train on it."""
        name = Path(video).name
        for v in self.videos:
            if video in (v.video, v.source_video) or (v.source_video and Path(v.source_video).name == name):
                return v
        return None

    def summary(self) -> dict:
        """The short form config.json, the log and MODEL_CARD.md carry."""
        pooled = [v.video for v in self.videos if v.found_by == "pooled"]
        return {
            "mode": self.mode,
            "focal": self.focal,
            "videos": len(self.videos),
            "self_calibrated": sum(v.found_by == "self-calibration" for v in self.videos),
            "pooled_f_norm": self.pooled_f_norm,
            "pooled_from": self.pooled_from,
            "on_pooled_focal": pooled,
        }

    def to_dict(self) -> dict:
        return {**asdict(self), "summary": self.summary()}

    @classmethod
    def from_dict(cls, d: dict) -> RunCameras:
        videos = [VideoK(**_video_k_fields(v)) for v in d.get("videos", [])]
        return cls(d["mode"], videos, d.get("focal"), d.get("pooled_f_norm"), list(d.get("pooled_from", [])))


def _video_k_fields(v: dict) -> dict:
    v = {**v, "size": tuple(v["size"]), "K_norm": tuple(v["K_norm"])}
    if "source" in v:  # cameras.json written before the field was named found_by
        v["found_by"] = v.pop("source")
    return v


def centred_K(f_norm: float, size: tuple[int, int]) -> tuple[float, float, float, float]:
    """Normalised K of square pixels with focal length f_norm * W and the principal point at the image centre."""
    w, h = size
    return (float(f_norm), float(f_norm) * w / h, (w - 1) / (2 * w), (h - 1) / (2 * h))


def camera_K(camera: dict, size: tuple[int, int]) -> tuple[float, float, float, float]:
    """Normalised K of a determined self-calibration (selfcalib.VideoCamera.as_dict): square pixels, its principal
    point where its reconstructions agreed on it (principal_point_from 'refined'), the image centre otherwise."""
    w, h = size
    f = float(camera["f_norm"])
    pp = camera.get("principal_point")
    if camera.get("principal_point_from") != "refined" or not pp:
        return centred_K(f, size)
    return (f, f * w / h, float(pp[0]) / w, float(pp[1]) / h)


def pooled_focal(f_norms: list[float]) -> float:
    """The median f/W of the determined videos (the middle two averaged for an even count)."""
    if not f_norms:
        raise ValueError("no determined video to pool")
    return float(np.median(np.asarray(f_norms, dtype=np.float64)))


def assign(videos: list[VideoInput], mode: str, focal: float | None = None, lens: str = "video") -> RunCameras:
    """Each video's K (and lens) for a run in `mode` (video | given: videos that carry their calibration,
    datasets.check_given); lens 'pinhole': every k1 0 (frames as stored). DataError saying what to do when a video's
    camera is missing."""
    cams = _assign(videos, mode, focal)
    if lens == "pinhole":
        cams = replace(cams, videos=[replace(v, k1=0.0) for v in cams.videos])
    return cams


def _assign(videos: list[VideoInput], mode: str, focal: float | None) -> RunCameras:
    if mode == "given":  # the data carries its calibration (datasets.check_given)
        return RunCameras(
            "given",
            [
                VideoK(
                    v.dataset, v.video, v.size, tuple(v.metadata_K), "given", source_video=v.source, k1=v.metadata_k1
                )
                for v in videos
            ],
        )
    if mode != "video":
        raise ConfigError(f"a run's cameras are assigned for --camera video or given, not '{mode}'")
    if focal is not None:
        return RunCameras(
            "video",
            [VideoK(v.dataset, v.video, v.size, centred_K(focal, v.size), "focal", **_calib(v)) for v in videos],
            focal=float(focal),
        )
    missing = [v for v in videos if v.camera is None]
    if missing:
        folders = sorted({v.dataset for v in missing})
        raise DataError(
            f"{len(missing)} shard(s) of dataset(s) {', '.join(folders)} (e.g. {missing[0].video}) were made before "
            f"self-calibration and carry no camera; run `camless calibrate DATASET_FOLDER` on each (no decoding "
            f"again), or pass --focal F or --camera net"
        )
    determined = [v for v in videos if v.camera.get("status") == "determined" and v.camera.get("f_norm")]
    if not determined:
        reasons = sorted({str(v.camera.get("reason") or "?") for v in videos})
        raise DataError(
            f"no video of this run has a determined camera ({len(videos)} undetermined: {'; '.join(reasons)}); "
            f"pass --focal F (f/W, if you know the camera) or --camera net (the paper's camera network)"
        )
    pooled = pooled_focal([float(v.camera["f_norm"]) for v in determined])
    names = [f"{v.dataset}/{v.video}" for v in determined]
    out = []
    for v in videos:
        if v in determined:
            out.append(
                VideoK(
                    v.dataset,
                    v.video,
                    v.size,
                    camera_K(v.camera, v.size),
                    "self-calibration",
                    **_calib(v),
                    k1=float(v.camera.get("k1") or 0.0) if v.camera.get("lens") == "radial" else 0.0,
                    principal_point_from=str(v.camera.get("principal_point_from") or "centre"),
                )
            )
        else:
            out.append(VideoK(v.dataset, v.video, v.size, centred_K(pooled, v.size), "pooled", **_calib(v)))
    return RunCameras("video", out, pooled_f_norm=pooled, pooled_from=names)


def _calib(v: VideoInput) -> dict:
    c = v.camera or {}
    n = c.get("n_windows")
    windows = f"{c.get('n_agreeing', 0)}/{n}" if n is not None else ""
    f = c.get("f_norm")
    return {
        "source_video": v.source,
        "status": str(c.get("status", "")),
        "reason": str(c.get("reason") or ""),
        "windows": windows,
        "f_norm_calibrated": None if f is None else float(f),
        "f_norm_spread": c.get("f_norm_spread"),
        "calib_seconds": c.get("seconds"),
        "calib_windows": list(c.get("windows") or []),
    }
