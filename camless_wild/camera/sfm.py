"""Structure from motion of one window of video frames with the focal length free: COLMAP through pycolmap.

The only module that imports pycolmap. One camera for all frames (SIMPLE_PINHOLE: one focal length, square pixels),
SIFT features, sequential matching, incremental mapping, then one global bundle adjustment that also refines the
principal point (measured: holding it at the centre when the truth is 4 % off biased f by +6 to +12 %). Where COLMAP's
defaults fail on driving video, measured on the windows of `benchmarks/calibrate.py` (BENCHMARKS.md, "Self-calibration on unseen cameras"; its history: docs/history/camera.md):
- the mapper starts from f = STARTS[0] * W with that focal length as a prior, and from the next start only when the
  first model registers too few frames or its principal point does not converge: COLMAP's own start (1.2 max(W, H), no prior) ended 20-40 % off on half of the
  windows, in reconstructions that turn 2-3 times more than the camera did; of several models the one with the lowest
  mean reprojection error wins (it was the one nearest the truth on every window measured);
- the initial pair may have less triangulation angle and more forward motion (INIT_*): with COLMAP's values a third of
  the windows registered 2-4 of 30 frames;
- bounded bundle adjustments and at most MAX_MODELS models: a real clip without rotation took 29 s for 30 frames. The
  bounds count iterations, not seconds, so that the answer does not depend on the machine's speed (a wall-time bound
  of 10 s cut a window's mapping on a slow day and moved the answer in the fourth digit).

Seeds are fixed and every mapping runs on one thread, in a new process of its own (map_start through fresh_process.py),
so the same frames give the same answer: COLMAP's RANSAC and mapper draw random numbers, and its mapper keeps state
between mappings of one process (a long reconstruction mapped after the windows in the same process moved in the fifth
digit from run to run; in a new process it gave the same answer to the last digit every time). Parallelism is across
mappings: the windows' threads each wait on their own process.

COLMAP's pixel convention puts the image's top-left corner at (0, 0) (pixel centres at +0.5): its principal point
(cx, cy) is (cx - 0.5, cy - 0.5) in geometry.py's convention (centres at integers). A focal length in pixels is the same
in both.
"""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from camless_wild import fresh_process
from camless_wild.camera.colmap import (  # noqa: F401 (the names sfm has always given)
    SEED,
    WORK_PREFIX,
    SfmUnavailable,
    load_pycolmap,
    quiet_native_stderr,
    version,
    work_folder,
)
from camless_wild.camera.feature_store import FrameStore, sequential_pairs
from camless_wild.camera.rotations import axes_ranges_deg, largest_angle_deg

STARTS = (0.5, 0.9)  # f / W the mapper starts from, the next only when the previous registers too few frames
MIN_REGISTERED = 0.8  # a start counts when its model holds this share of the frames
INIT_MIN_TRI_ANGLE = 8.0  # degrees (COLMAP: 16)
INIT_MAX_FORWARD_MOTION = 0.99  # (COLMAP: 0.95)
MAX_REPROJECTION_PX = 2.0  # COLMAP drops observations beyond 4 px; a mean beyond 2 px is a broken model
PP_MAX_SHIFT = 0.15  # of the image size: a principal point refined further from the centre is not believed
MAX_MODELS = 3  # per start (COLMAP: 50); measured: at most 2 on every window of benchmarks/calibrate.py
LONG_BA_ITERATIONS = 5  # global adjustments while mapping a long reconstruction (~80 % of its mapping time at 20)
FINAL_BA_ITERATIONS = 100  # the final adjustments (Ceres' default); `Fit.converged` says whether that was enough


@dataclass(frozen=True)
class Fit:
    """One final bundle adjustment of a model: the camera it ends at and how well it is determined."""

    f_px: float
    principal_point: tuple[float, float]  # (cx, cy) in pixels, geometry.py's convention (centres at integers)
    k1: float  # 0 for the pinhole fit (k held)
    reprojection_px: float
    converged: bool  # Ceres ended by convergence, not by the iteration bound or a failure
    sigma_f: float | None  # the focal length's standard deviation over f, from the adjustment's covariance
    sigma_k1: float | None  # k1's standard deviation (radial fits)
    pp_refined: bool  # the principal point was free and stayed within PP_MAX_SHIFT (else held at the centre)

    def as_dict(self) -> dict:
        return {
            "f_px": self.f_px,
            "principal_point": list(self.principal_point),
            "k1": self.k1,
            "reprojection_px": self.reprojection_px if np.isfinite(self.reprojection_px) else None,
            "converged": self.converged,
            "sigma_f": self.sigma_f,
            "sigma_k1": self.sigma_k1,
            "pp_refined": self.pp_refined,
        }


@dataclass(frozen=True)
class Reconstruction:
    """The largest model COLMAP made of one set of frames from one start; its numbers are the pinhole fit's (k1 held
    at 0), the radial fit (k1 free) beside them."""

    n_images: int  # frames given
    n_registered: int  # frames in the largest model
    n_models: int
    f_px: float | None  # focal length in pixels of the given frames; None when nothing was reconstructed
    principal_point: tuple[float, float] | None  # (cx, cy) in pixels, geometry.py's convention (centres at integers)
    rotation_deg: float  # the largest angle between the orientations of two registered frames
    step_deg: float  # the largest angle between two consecutive registered frames
    n_points: int
    reprojection_px: float
    seconds: float
    start: float | None = None  # the f / W the mapper started from
    pp_refined: bool = False  # the final adjustment with the principal point free converged (else: held at the centre)
    alternatives: tuple = ()  # the other starts' Reconstructions
    rotations: tuple = field(default=(), repr=False)  # world-to-camera rotation [3, 3] of each registered frame
    pinhole: Fit | None = None
    radial: Fit | None = None
    axes_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the range of pitch, yaw and roll over the frames

    @property
    def registered_fraction(self) -> float:
        return self.n_registered / max(self.n_images, 1)

    @property
    def valid(self) -> bool:
        """A model with a focal length whose mean reprojection error is finite and under MAX_REPROJECTION_PX (the final
        bundle adjustment of an ill-conditioned window can diverge: 1e151 px measured on a real clip)."""
        return self.f_px is not None and np.isfinite(self.f_px) and 0 <= self.reprojection_px <= MAX_REPROJECTION_PX

    def as_dict(self) -> dict:
        return {
            "f_norm_start": self.start,
            "f_px": self.f_px,
            "principal_point": None if self.principal_point is None else list(self.principal_point),
            "rotation_deg": self.rotation_deg,
            "axes_deg": list(self.axes_deg),
            "step_deg": self.step_deg,
            "registered": self.n_registered,
            "images": self.n_images,
            "models": self.n_models,
            "points": self.n_points,
            "reprojection_px": self.reprojection_px if np.isfinite(self.reprojection_px) else None,
            "valid": self.valid,
            "pp_refined": self.pp_refined,
            "pinhole": None if self.pinhole is None else self.pinhole.as_dict(),
            "radial": None if self.radial is None else self.radial.as_dict(),
        }


def choose(recs: list[Reconstruction]) -> Reconstruction:
    """Of the starts whose model registers MIN_REGISTERED of the frames, the lowest mean reprojection error (ties: the
    earlier start); when none does, the one that registers the most."""
    full = [r for r in recs if r.valid and r.registered_fraction >= MIN_REGISTERED]
    if full:
        return min(full, key=lambda r: r.reprojection_px)
    return max(recs, key=lambda r: r.n_registered)


def _mapping_options(pycolmap, plain: bool = False, threads: int = 1, long: bool = False):
    """The incremental mapper's options: one thread, fixed seeds; plain: COLMAP's own settings otherwise (on `threads`
    threads); long: the cheap global bundle adjustments of a long reconstruction."""
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = 1
    mapping.mapper.num_threads = 1
    mapping.random_seed = SEED
    mapping.mapper.random_seed = SEED
    mapping.triangulation.random_seed = SEED
    mapping.extract_colors = False
    if plain:  # the anchor: COLMAP's settings, on every thread given
        mapping.num_threads = mapping.mapper.num_threads = threads
        return mapping
    # driving video moves forward: COLMAP's defaults (an initial pair with 16 degrees of triangulation and at most 95 %
    # forward motion) left 2-4 of 30 frames registered on a third of our benchmark's windows
    mapping.mapper.init_min_tri_angle = INIT_MIN_TRI_ANGLE
    mapping.mapper.init_max_forward_motion = INIT_MAX_FORWARD_MOTION
    # the mapper holds k1 at 0 (freed only in the final adjustment): refined from the first pair on, it ran to 2.5 on a
    # pinhole street and the window registered 2 of 30 frames
    mapping.ba_refine_extra_params = False
    # bounded bundle adjustments: on a real clip without rotation (ill-conditioned) the defaults took 29 s for 30 frames
    mapping.ba_global_max_num_iterations = LONG_BA_ITERATIONS if long else 20
    mapping.ba_local_max_num_iterations = 10
    mapping.ba_global_max_refinements = 1 if long else 2
    mapping.ba_local_max_refinements = 1
    mapping.max_num_models = MAX_MODELS  # no max_runtime_seconds: a time bound makes the answer the machine's
    return mapping


def _rotations(model) -> list[np.ndarray]:
    """The world-to-camera rotation [3, 3] of each registered image of a model, by image name."""
    reg = sorted(model.images.values(), key=lambda im: im.name)
    return [np.asarray(im.cam_from_world().rotation.matrix()) for im in reg]


def _summary(
    model, fit: Fit | None, n_images: int, seconds: float, start: float | None, n_models: int
) -> Reconstruction:
    if model is None or model.num_reg_images() == 0:
        return Reconstruction(n_images, 0, n_models, None, None, 0.0, 0.0, 0, float("nan"), seconds, start)
    rotations = _rotations(model)
    if fit is None:  # the plain anchor: the model as the mapper left it
        cam = next(iter(model.cameras.values()))
        f, pp, rep = float(cam.params[0]), (float(cam.params[1]) - 0.5, float(cam.params[2]) - 0.5), None
    else:
        f, pp, rep = fit.f_px, fit.principal_point, fit.reprojection_px
    return Reconstruction(
        n_images=n_images,
        n_registered=model.num_reg_images(),
        n_models=n_models,
        f_px=f,
        principal_point=pp,
        rotation_deg=largest_angle_deg(rotations),
        step_deg=max((largest_angle_deg([a, b]) for a, b in zip(rotations, rotations[1:])), default=0.0),
        n_points=model.num_points3D(),
        reprojection_px=float(model.compute_mean_reprojection_error()) if rep is None else rep,
        seconds=seconds,
        start=start,
        pp_refined=False if fit is None else fit.pp_refined,
        rotations=tuple(rotations),
        axes_deg=axes_ranges_deg(rotations),
    )


def _adjust(pycolmap, model, radial: bool, principal_point: bool, covariance: bool):
    """One global bundle adjustment of a copy of model with f free, the principal point free or held, k1 free (radial) or
    held at 0 -> (the copy, converged, (sigma_f / f, sigma_k1) or Nones)."""
    m = pycolmap.Reconstruction(model)
    cam = next(iter(m.cameras.values()))
    if not radial:
        params = np.array(cam.params)
        params[3] = 0.0
        cam.params = params
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_principal_point = principal_point
    ba.refine_extra_params = radial
    ba.print_summary = False
    ba.ceres.solver_options.max_num_iterations = FINAL_BA_ITERATIONS
    # one thread: above 50,000 residuals (a long reconstruction) Ceres sums in threads, and the same frames gave f/W
    # 0.6192 and 0.6218 on two runs
    ba.ceres.solver_options.num_threads = 1
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in m.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, m)
    summary = adjuster.solve()
    m.update_point_3d_errors()  # compute_mean_reprojection_error reads the errors stored per point
    converged = summary.termination_type == pycolmap.BundleAdjustmentTerminationType.CONVERGENCE
    sigma = (None, None)
    if covariance and converged:
        cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), m, adjuster)
        c = None if cov is None else cov.get_other_params_cov(cam.params)  # the free parameters: f, (cx, cy), (k)
        d = None if c is None else np.diag(c)
        if d is not None and np.isfinite(d).all() and (d >= 0).all():
            sigma = (float(np.sqrt(d[0]) / cam.params[0]), float(np.sqrt(d[-1])) if radial else None)
    return m, converged, sigma


def _final_fit(pycolmap, model, w: int, h: int, radial: bool, covariance: bool) -> Fit:
    """The final adjustment of a mapped model (k1 free or held at 0), the principal point free too (measured: holding it
    at the centre when the truth is 4 % off biased f by +6 to +12 %); held at the centre when the free one diverges
    (seen on windows without rotation, and on windows the mapper got wrong: the mean reprojection error went to 1e151
    px) or moves the principal point more than PP_MAX_SHIFT of the image size."""
    m, converged, sigma = _adjust(pycolmap, model, radial, True, covariance)
    cam = next(iter(m.cameras.values()))
    rep = float(m.compute_mean_reprojection_error())
    cx, cy = float(cam.params[1]), float(cam.params[2])
    shifted = abs(cx / w - 0.5) > PP_MAX_SHIFT or abs(cy / h - 0.5) > PP_MAX_SHIFT
    refined = np.isfinite(rep) and rep <= MAX_REPROJECTION_PX and np.isfinite(cam.params).all() and not shifted
    if not refined:
        m, converged, sigma = _adjust(pycolmap, model, radial, False, covariance)
        cam = next(iter(m.cameras.values()))
        rep = float(m.compute_mean_reprojection_error())
    p = [float(v) for v in cam.params]
    return Fit(p[0], (p[1] - 0.5, p[2] - 0.5), p[3] if radial else 0.0, rep, bool(converged), *sigma, bool(refined))


def map_start(
    db: Path,
    images: Path,
    names: list[str],
    size: tuple[int, int],
    start: float | None,
    plain: bool = False,
    threads: int = 1,
    long: bool = False,
    min_rotation: float = 0.0,
) -> Reconstruction:
    """One mapping of the named images of a database (a copy: its camera is set here) from the focal length start * W
    (None: COLMAP's own start, no prior), ended by the two final fits -> its Reconstruction (seconds: its own). A model
    that turns less than min_rotation degrees gets no final fits (pinhole and radial None): a caller that asks for
    that rotation could not use them, and on a model without rotation they are the slowest part (4 adjustments that
    do not converge: 50-65 s of a 24-frame clip)."""
    pycolmap = load_pycolmap()
    t1 = time.time()
    w, h = size
    database = pycolmap.Database.open(db)
    for cam in database.read_all_cameras():
        cam.params = [1.2 * max(w, h) if start is None else start * w, w / 2, h / 2, 0.0]
        cam.has_prior_focal_length = start is not None
        database.update_camera(cam)
    database.close()
    mapping = _mapping_options(pycolmap, plain, threads, long)
    mapping.image_names = list(names)
    with quiet_native_stderr():
        models = pycolmap.incremental_mapping(db, images, Path(db).with_suffix(""), options=mapping)
        best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
        fit = radial = None
        turns = best is not None and largest_angle_deg(_rotations(best)) >= min_rotation
        if best is not None and best.num_reg_images() >= 2 and not plain and turns:
            fit = _final_fit(pycolmap, best, w, h, False, True)
            radial = _final_fit(pycolmap, best, w, h, True, True)
    rec = _summary(best, fit, len(names), time.time() - t1, start, len(models))
    return replace(rec, pinhole=fit, radial=radial)


def map_frames(
    store,
    frames: list[int],
    starts: tuple[float | None, ...] = STARTS,
    threads: int = 1,
    plain: bool = False,
    long: bool = False,
    every_start: bool = False,
    offsets: tuple[int, ...] | None = None,
    min_rotation: float = 0.0,
    speculate: bool = False,
) -> Reconstruction:
    """Frames of a FrameStore (feature_store.py; their pairs matched here if not yet) -> the chosen reconstruction
    (`choose`) of the mapper started from the focal lengths start * W: the first, and the others (in `threads` threads)
    when every_start or when the first registers fewer than MIN_REGISTERED of the frames; those tried and not chosen in
    `alternatives`. speculate: the others start at once with the first, on the cores a lone mapping leaves idle, and
    are killed if the first is enough (the same answer as one after the other: each start maps in its own process). Each model ends with two final adjustments, with the covariance of f (and k1): k1 held at 0 (the
    Reconstruction's numbers) and k1 free (`radial`). long: cheap global adjustments while mapping. offsets: the frame pairs matched (feature_store.sequential_pairs;
    None: COLMAP's sequential overlap). min_rotation: no final fits of a model that turns less (map_start). Each start maps
    in a new process (map_start through fresh_process.py: no state of earlier mappings reaches it).
    plain: COLMAP as it comes (its mapper settings and start, no final adjustment; the benchmark's anchor)."""

    t0 = time.time()
    store.match(sequential_pairs(frames, offsets=offsets))
    shared = time.time() - t0
    if plain:
        starts = (None,)
    names = [store.name(i) for i in frames]

    def run(k: int, cancel: threading.Event | None = None) -> Reconstruction:
        job = (store.copy_database("long" if long else "map"), store.images, names, store.size, starts[k], plain)
        rec = fresh_process.call(
            "camless_wild.camera.sfm:map_start", *job, threads, long, min_rotation, folder=store.work, cancel=cancel
        )
        return replace(rec, seconds=shared + rec.seconds)

    def enough(first: Reconstruction) -> bool:
        return len(starts) == 1 or (first.valid and first.registered_fraction >= MIN_REGISTERED and first.pp_refined)

    if every_start:
        with ThreadPoolExecutor(max(1, min(threads, len(starts)))) as pool:
            recs = list(pool.map(run, range(len(starts))))
    elif speculate and len(starts) > 1:
        stop = threading.Event()
        with ThreadPoolExecutor(len(starts)) as pool:
            later = [pool.submit(run, k, stop) for k in range(1, len(starts))]
            try:
                recs = [run(0)]
            except BaseException:
                stop.set()
                raise
            if enough(recs[0]):
                stop.set()
                for f in later:  # killed: what they would have found is not asked for
                    with contextlib.suppress(fresh_process.Cancelled):
                        f.result()
            else:
                recs += [f.result() for f in later]
    else:
        recs = [run(0)]
        if not enough(recs[0]):
            with ThreadPoolExecutor(max(1, min(threads, len(starts) - 1))) as pool:
                recs += pool.map(run, range(1, len(starts)))
    best = choose(recs)
    others = tuple(r for r in recs if r is not best)
    return replace(best, seconds=time.time() - t0, alternatives=others)


def reconstruct(
    jpegs: list[bytes],
    size: tuple[int, int],
    threads: int = 1,
    starts: tuple[float | None, ...] = STARTS,
    plain: bool = False,
) -> Reconstruction:
    """JPEG-coded frames of one camera, in time order, all of `size` (W, H) -> map_frames on all of them (features on
    `threads` threads)."""

    with FrameStore(
        lambda i: jpegs[i], size, range(len(jpegs)), threads, matcher="colmap" if plain else "exact"
    ) as store:
        return map_frames(store, list(range(len(jpegs))), starts, threads, plain)
