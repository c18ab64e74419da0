"""The synthetic world: the procedural street of street.py filmed by a known pinhole camera (ground truth for every
claim), rendered by ray casting with supersampling, and written as a video with its depth, poses and camera.

The camera drives forward with smooth yaw (turning left and right), small pitch and roll. Poses are camera-to-world
4x4 (like KITTI odometry). T_{t->s} for warping = inv(pose_s) @ pose_t.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from camless_wild.camera.lens import covers_frame, is_pinhole, undistort
from camless_wild.errors import ConfigError
from camless_wild.io import atomic_replace
from camless_wild.world.car import draw_car
from camless_wild.world.street import PixelGrid, World


@dataclass(frozen=True)
class SynthConfig:
    width: int = 192
    height: int = 64
    frames: int = 100
    seed: int = 0
    fps: float = 10.0
    fx_norm: float = 0.70  # fx / W; square pixels, so fy / H = fx_norm * W / H (deliberately not KITTI's 0.58)
    cx_norm: float = 0.52
    cy_norm: float = 0.46
    speed: float = 1.2  # metres per frame (mean): 12 m/s at 10 fps
    yaw_amplitude: float = 0.12  # radians
    pitch_amplitude: float = 0.02
    roll_amplitude: float = 0.015
    supersample: int = 2
    blur: float = 0.0  # sigma (pixels) of a Gaussian lens blur of the colour image; 0: none
    k1: float = 0.0  # radial distortion (lens.py, COLMAP's RADIAL): x_d = x_u (1 + k1 r^2 + k2 r^4); 0, 0: a pinhole
    k2: float = 0.0
    bonnet: float = 0.0  # the car's bonnet: a static band over this share of the frame's height at its centre; 0: none
    overlay: bool = False  # a burned-in logo and clock in the top-left corner (the clock ticks once a second)

    @property
    def K_norm(self) -> tuple[float, float, float, float]:
        return (self.fx_norm, self.fx_norm * self.width / self.height, self.cx_norm, self.cy_norm)

    def validate(self) -> SynthConfig:
        """ConfigError for a camera or a motion no video can have; returns self."""

        checks = (
            ("--fps", self.fps, math.isfinite(self.fps) and round(self.fps) >= 1, "a frame rate of 1 or more"),
            ("--fx", self.fx_norm, math.isfinite(self.fx_norm) and 0 < self.fx_norm < 100, "f/W, e.g. 0.7"),
            ("--cx", self.cx_norm, math.isfinite(self.cx_norm) and 0 <= self.cx_norm <= 1, "cx/W, within 0..1"),
            ("--cy", self.cy_norm, math.isfinite(self.cy_norm) and 0 <= self.cy_norm <= 1, "cy/H, within 0..1"),
            ("speed", self.speed, math.isfinite(self.speed) and self.speed > 0, "metres a frame, above 0"),
            ("supersample", self.supersample, self.supersample >= 1, "samples a pixel's side, 1 or more"),
            ("blur", self.blur, math.isfinite(self.blur) and self.blur >= 0, "a sigma in pixels, 0 or more"),
            ("--k1", self.k1, math.isfinite(self.k1) and abs(self.k1) < 2, "a radial coefficient, e.g. -0.1"),
            ("--k2", self.k2, math.isfinite(self.k2) and abs(self.k2) < 2, "a radial coefficient, e.g. 0.02"),
            ("--bonnet", self.bonnet, math.isfinite(self.bonnet) and 0 <= self.bonnet <= 0.5, "a share 0..0.5 of H"),
        )
        for name, value, ok, what in checks:
            if not ok:
                raise ConfigError(f"{name} must be {what}, not {value}")
        for name in ("yaw", "pitch", "roll"):
            v = getattr(self, f"{name}_amplitude")
            if not (math.isfinite(v) and abs(v) < 1.5):
                raise ConfigError(f"--{name} is an amplitude in radians (e.g. 0.1), not {v}")
        fx, _, cx, cy = self.K_norm
        if not covers_frame(
            self.k1, self.k2, self.width, self.height, fx * self.width, cx * self.width, cy * self.height
        ):
            raise ConfigError(
                f"the lens k1 {self.k1:g}, k2 {self.k2:g} folds back inside the frame at f/W {fx:g} (two directions "
                "would land on one pixel): give a smaller |k1| or |k2|, or a longer focal length"
            )
        return self

    @property
    def K(self) -> np.ndarray:
        fx, fy, cx, cy = self.K_norm
        return np.array([[fx * self.width, 0, cx * self.width], [0, fy * self.height, cy * self.height], [0, 0, 1.0]])


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def trajectory(cfg: SynthConfig) -> np.ndarray:
    """Camera-to-world poses [N, 4, 4]: forward driving with yaw turns, pitch and roll oscillations."""
    rng = np.random.default_rng(cfg.seed + 1_000_003)
    ph = rng.uniform(0, 2 * np.pi, 4)
    p_yaw, p_pitch, p_roll = rng.uniform(40, 70), rng.uniform(15, 30), rng.uniform(20, 35)
    speed = cfg.speed * rng.uniform(0.85, 1.15)
    poses = np.tile(np.eye(4), (cfg.frames, 1, 1))
    x = z = 0.0
    for i in range(cfg.frames):
        yaw = cfg.yaw_amplitude * np.sin(2 * np.pi * i / p_yaw + ph[0])
        pitch = cfg.pitch_amplitude * np.sin(2 * np.pi * i / p_pitch + ph[1])
        roll = cfg.roll_amplitude * np.sin(2 * np.pi * i / p_roll + ph[2])
        bounce = 0.02 * np.sin(2 * np.pi * i / 9.0 + ph[3])
        poses[i, :3, :3] = rotation(yaw, pitch, roll)
        poses[i, :3, 3] = [x, bounce, z]
        v = speed * (1 + 0.1 * np.sin(2 * np.pi * i / 50.0))
        x = float(np.clip(x + v * np.sin(yaw), -1.2, 1.2))
        z += v * np.cos(yaw)
    return poses


def pixel_rays(cfg: SynthConfig, offsets: list[tuple[float, float]]) -> list[np.ndarray]:
    """Camera-frame rays with z = 1, [H*W, 3], for each sub-pixel offset (pixel centres at integers); through the lens
    (cfg.k1, cfg.k2) the pixel's distorted normalised coordinates are undistorted first."""
    Kinv = np.linalg.inv(cfg.K)
    v, u = np.meshgrid(np.arange(cfg.height, dtype=np.float64), np.arange(cfg.width, dtype=np.float64), indexing="ij")
    out = []
    for du, dv in offsets:
        pix = np.stack([u.ravel() + du, v.ravel() + dv, np.ones(u.size)], 1)
        rays = pix @ Kinv.T
        if not is_pinhole(cfg.k1, cfg.k2):
            rays[:, 0], rays[:, 1] = undistort(rays[:, 0], rays[:, 1], cfg.k1, cfg.k2)
        out.append(rays)
    return out


class Renderer:
    def __init__(self, cfg: SynthConfig, cull: bool = True):
        self.cfg = cfg
        self.cull = cull  # False: every ray against every object (the plain formula the culling is tested against)
        self.poses = trajectory(cfg)
        self.world = World(cfg.seed, float(self.poses[-1, 2, 3]) + 10)
        s = cfg.supersample
        offs = [((i + 0.5) / s - 0.5, (j + 0.5) / s - 0.5) for j in range(s) for i in range(s)]
        self.sub_rays = pixel_rays(cfg, offs)
        self.centre_rays = pixel_rays(cfg, [(0.0, 0.0)])[0]

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i -> (RGB uint8 [H,W,3], depth float32 [H,W] (camera z, 0 = sky), surface kind int8 [H,W])."""
        cfg, pose = self.cfg, self.poses[i]
        R, o = pose[:3, :3], pose[:3, 3]
        # every sub-pixel set and the centre set in one intersection (the same arithmetic per ray, once per object);
        # with one sample a pixel the sample is the centre ray
        sets = self.sub_rays + ([self.centre_rays] if cfg.supersample > 1 else [])
        n = cfg.height * cfg.width
        grid = PixelGrid(cfg.K, R, cfg.width, cfg.height, len(sets), (cfg.k1, cfg.k2)) if self.cull else None
        d = np.concatenate(sets) @ R.T
        hit = self.world.intersect(o, d, grid)
        m = n * len(self.sub_rays)
        colour = self.world.shade(o, d[:m], *(x[:m] for x in hit))
        acc = np.zeros((n, 3), np.float32)
        for k in range(len(self.sub_rays)):
            acc += colour[k * n : (k + 1) * n]
        col = acc / len(self.sub_rays)
        if cfg.blur > 0:  # the lens: without it one sample a pixel aliases the textures into flicker
            import cv2  # lazy: spares importing cv2

            col = cv2.GaussianBlur(col.reshape(cfg.height, cfg.width, 3), (0, 0), cfg.blur).reshape(n, 3)
        img = (col * 255 + 0.5).clip(0, 255).astype(np.uint8).reshape(cfg.height, cfg.width, 3)
        t, kind = hit[0][-n:], hit[1][-n:]
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(cfg.height, cfg.width)  # rays have z = 1
        if cfg.bonnet > 0 or cfg.overlay:
            draw_car(img, depth, cfg.bonnet, cfg.overlay, i / cfg.fps)
        return img, depth, kind.reshape(cfg.height, cfg.width)


_RENDERER: Renderer | None = None  # one per render process


def _render_init(cfg: SynthConfig) -> None:
    global _RENDERER
    _RENDERER = Renderer(cfg)


def _render_one(i: int) -> tuple[np.ndarray, np.ndarray]:
    img, depth, _ = _RENDERER.render(i)
    return img, depth


def render_workers(cfg: SynthConfig) -> int:
    """Processes for rendering cfg: one per core for renders that take more than a few seconds (~0.6 us a ray on one
    core), one otherwise (starting a process costs ~0.5 s)."""

    rays = cfg.width * cfg.height * cfg.frames * (cfg.supersample**2 + (cfg.supersample > 1))
    return 1 if rays < 2e7 else max(1, min(os.cpu_count() or 1, cfg.frames // 4))


def render_frames(cfg: SynthConfig, workers: int | None = None):
    """Frames 0.. of cfg in order, as (RGB uint8 [H,W,3], depth float32 [H,W]); rendered in `workers` processes (default
    render_workers(cfg)); every frame is the same bit for bit whatever the number of processes."""
    workers = render_workers(cfg) if workers is None else workers
    if workers <= 1:
        r = Renderer(cfg)
        for i in range(cfg.frames):
            img, depth, _ = r.render(i)
            yield img, depth
        return

    with mp.get_context("spawn").Pool(workers, initializer=_render_init, initargs=(cfg,)) as pool:
        yield from pool.imap(_render_one, range(cfg.frames), chunksize=2)


def file_stem(cfg: SynthConfig, name: str | None = None) -> str:
    """The file stem of cfg's video and sidecar: `name`, or one made of the seed, size and frames; ConfigError for a
    name that is not a plain file stem (it would write outside the output folder)."""

    stem = name or f"synth_s{cfg.seed}_{cfg.width}x{cfg.height}_{cfg.frames}"
    if Path(stem).name != stem or stem in (".", "..") or "\0" in stem:
        raise ConfigError(f"--name is a file stem inside --out (no folders), not '{stem}'")
    return stem


def write_synthetic(
    out_dir: Path, cfg: SynthConfig, name: str | None = None, progress=None, workers: int | None = None
) -> tuple[Path, Path]:
    """Render cfg.frames frames (in `workers` processes, see render_frames); write an H.264 mp4 (PyAV) and the
    ground-truth sidecar npz of the same stem."""
    import av  # lazy: spares importing av

    cfg.validate()
    stem = file_stem(cfg, name)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mp4, npz = out_dir / f"{stem}.mp4", out_dir / f"{stem}.npz"
    poses = trajectory(cfg)
    depths = np.zeros((cfg.frames, cfg.height, cfg.width), np.float32)
    tmp_mp4 = out_dir / f"{stem}.tmp.mp4"
    with av.open(str(tmp_mp4), "w", options={"movflags": "+faststart"}) as c:
        s = c.add_stream("libx264", rate=int(round(cfg.fps)))
        s.width, s.height, s.pix_fmt = cfg.width, cfg.height, "yuv444p"  # 4:2:0 alone costs 10 dB on these textures
        # x264's macroblock tree reads uninitialised memory: without it the same frames always encode to the same bytes
        s.options = {"crf": "12", "preset": "medium", "x264-params": "no-mbtree=1"}
        for i, (img, depth) in enumerate(render_frames(cfg, workers)):
            depths[i] = depth
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
            if progress:
                progress(1)
        for p in s.encode():
            c.mux(p)
    tmp_npz = out_dir / f"{stem}.tmp.npz"
    np.savez_compressed(
        tmp_npz,
        camless_synthetic=np.array(1),
        depth=depths,
        poses=poses,
        K=cfg.K,
        K_normalized=np.array(cfg.K_norm),
        distortion=np.array([cfg.k1, cfg.k2]),  # lens.py's k1, k2 (normalised coordinates: unchanged by a resize)
        fps=np.array(cfg.fps),
        size=np.array([cfg.width, cfg.height]),
        config=np.array(json.dumps(asdict(cfg))),
    )
    atomic_replace(tmp_npz, npz)
    atomic_replace(tmp_mp4, mp4)
    return mp4, npz
