"""The evaluation protocols as functions: KITTI Eigen (velodyne or improved ground truth), odometry ATE, intrinsics, shards."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from camless_wild.camera.lens import undistort_image, undistortion_maps
from camless_wild.camera.video_cameras import camera_K
from camless_wild.data.camera_stage import self_calibrate_images
from camless_wild.data.datasets import open_dataset, resolve_data
from camless_wild.data.kitti.groundtruth import load_gt, read_depth_png, velodyne_depth
from camless_wild.data.kitti.layout import KittiOdometry, KittiRaw, normalise_K, read_split
from camless_wild.data.shards import ShardReader
from camless_wild.errors import DataError
from camless_wild.eval.depth import METRIC_KEYS, disp_to_gt_size, evaluate_depth
from camless_wild.eval.pose import ate_windows, local_from_global
from camless_wild.inference import LoadedModel, describe, intrinsics_summary, predict_disparity, predict_pairs


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path} is not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _missing_error(what: str, missing: list[str], total: int) -> DataError:
    return DataError(
        f"{len(missing)} of {total} split frames have no {what} (first: {', '.join(missing[:3])}); "
        f"add them, or pass --skip-missing to evaluate the rest"
    )


def load_predictions(path: Path, n: int) -> list[np.ndarray]:
    """External disparities: one .npy [N, h, w] (monodepth2's --ext_disp_to_eval) or a folder of per-frame .npy files."""
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.npy"))
        arrs = [np.load(f, allow_pickle=False) for f in files]
    elif p.is_file():
        a = np.load(p, allow_pickle=False)
        arrs = list(a) if a.ndim == 3 else [a]
    else:
        raise DataError(f"predictions {p} do not exist")
    if len(arrs) != n:
        raise DataError(f"{p} holds {len(arrs)} disparity maps for {n} split frames")
    return [np.asarray(a, dtype=np.float32) for a in arrs]


def kitti_depth(
    loaded: LoadedModel | None,
    root: Path,
    split: str,
    benchmark: bool = False,
    gt_file: Path | None = None,
    post_process: bool = False,
    save_predictions: Path | None = None,
    skip_missing: bool = False,
    progress: Callable[[int], None] | None = None,
    batch_size: int = 8,
    predictions: Path | None = None,
    median_scaling: bool = True,
    on_total: Callable[[int], None] | None = None,
) -> dict:
    """Eigen protocol (docs/method.md section 5): direct resize to the train size, disparity resized to the GT size, Garg crop,
    1e-3 < gt < 80, per-image median scaling, clamp. benchmark=True uses the annotated (improved) ground truth with
    monodepth2's mask for it: gt > 0, no crop, no cap on the mask (the prediction is still clamped to [1e-3, 80]).
    predictions: evaluate external disparities (1/depth, any size) instead of a model."""
    kitti = KittiRaw(root)
    lines = read_split(split)
    if on_total:
        on_total(len(lines))
    gts = None
    if gt_file is not None:
        gts, names = load_gt(gt_file)
        if len(gts) != len(lines):
            raise DataError(
                f"{gt_file} holds {len(gts)} ground-truth maps but the split names {len(lines)} frames; "
                f"export the ground truth for the same split"
            )
    images, missing, keep = [], [], []
    for i, ln in enumerate(lines):
        p = kitti.image(ln.folder, ln.frame, ln.cam)
        images.append(p)
        if p is None:
            missing.append(str(kitti.root / ln.folder / f"image_0{ln.cam}" / "data" / f"{ln.frame:010d}.png"))
        elif gts is None and benchmark and kitti.annotated(ln) is None:
            missing.append(f"annotated depth of {ln.folder} {ln.frame:010d}")
        elif gts is None and not benchmark and not kitti.velodyne(ln).is_file():
            missing.append(str(kitti.velodyne(ln)))
        else:
            keep.append(i)
    if missing and not skip_missing:
        raise _missing_error("image or ground truth", missing, len(lines))
    preds, gt_list = [], []

    def frames():
        for i in keep:
            yield _read_rgb(images[i])

    if predictions is not None:
        ext = load_predictions(predictions, len(lines))
        disps = ((ext[i], None) for i in keep)
    else:
        disps = predict_disparity(loaded, frames(), batch_size=batch_size, post_process=post_process)
    for i, (disp, _) in zip(keep, disps):
        ln = lines[i]
        if gts is not None:
            gt = gts[i]
        elif benchmark:
            gt = read_depth_png(kitti.annotated(ln))
        else:
            gt = velodyne_depth(kitti.calib_dir(ln), kitti.velodyne(ln), ln.cam)
        gt_list.append(gt)
        preds.append(disp_to_gt_size(disp, *gt.shape))
        if save_predictions is not None:
            save_predictions.mkdir(parents=True, exist_ok=True)
            np.save(save_predictions / f"{ln.drive}_{ln.frame:010d}_{ln.cam}.npy", disp.astype(np.float32))
        if progress:
            progress(1)
    if not gt_list:
        raise DataError("no split frame could be evaluated")
    # monodepth2's evaluate_depth.py: the Garg crop and 1e-3 < gt < 80 for `eigen`; gt > 0 alone for the annotated GT
    m = evaluate_depth(
        gt_list,
        preds,
        median_scaling=median_scaling,
        garg_crop=not benchmark,
        mask="positive" if benchmark else "range",
    )
    who = (
        describe(loaded)
        if loaded is not None
        else {"checkpoint": None, "predictions": str(predictions), "config": None}
    )
    return {
        **{k: m[k] for k in METRIC_KEYS},
        "scale_median": m.get("scale_median"),
        "scale_std": m.get("scale_std"),
        "n_images": m["n_images"],
        "n_skipped": len(lines) - len(keep),
        "split": split,
        "median_scaling": median_scaling,
        "ground_truth": "annotated" if benchmark else "velodyne",
        "post_process": post_process,
        **who,
    }


def _odom_frames(odom: KittiOdometry, seq: str, n: int, cam: int = 2):
    for i in range(n):
        p = odom.image(seq, i, cam)
        if p is None:
            raise DataError(f"sequence {seq}: image {i:06d} is missing under {odom.root / 'sequences'}")
        yield _read_rgb(p)


def kitti_odometry(
    loaded: LoadedModel,
    root: Path,
    seqs: list[str],
    progress: Callable[[int], None] | None = None,
    self_calibration: bool = False,
) -> dict:
    """ATE over 5-frame windows per sequence (mean, std), against poses/XX.txt, plus the intrinsics against calib.txt:
    the camera net's per pair (mean, std) for a --camera net run, and with self_calibration the sequence's own
    self-calibration (data.camera_stage.self_calibrate_images: what --camera video would train it on)."""
    odom = KittiOdometry(root)
    out = {"sequences": {}, **describe(loaded)}
    for seq in seqs:
        gt = odom.poses(seq)
        n = len(gt)
        missing = [i for i in range(n) if odom.image(seq, i) is None]
        if missing:
            raise DataError(
                f"sequence {seq}: {len(missing)} of {n} images missing (first: {missing[:3]}); the poses file has {n} lines"
            )
        T, Kn = predict_pairs(loaded, _progress(_odom_frames(odom, seq, n), progress))
        ates = ate_windows(T, local_from_global(gt))
        first = _read_rgb(odom.image(seq, 0))
        calib = normalise_K(odom.intrinsics(seq), (first.shape[1], first.shape[0]))
        res = {"ate_mean": float(ates.mean()), "ate_std": float(ates.std()), "n_pairs": int(len(T))}
        if loaded.config.model.camera == "net":
            res["intrinsics"] = intrinsics_summary(Kn, calib)
        if self_calibration:
            cam = self_calibrate_images(
                lambda i, s=seq: _read_rgb(odom.image(s, i)), n, (first.shape[1], first.shape[0])
            )
            res["self_calibration"] = {
                **{
                    k: cam[k]
                    for k in (
                        "status",
                        "reason",
                        "f_norm",
                        "f_norm_spread",
                        "n_windows",
                        "n_agreeing",
                        "seconds",
                        "lens",
                        "k1",
                    )
                },
                "intrinsics": None
                if cam["normalized"] is None
                else intrinsics_summary(np.array([cam["normalized"]]), calib),
            }
        out["sequences"][seq] = res
    return out


def _progress(it, progress):
    for x in it:
        if progress:
            progress(1)
        yield x


def run_lens(cameras) -> tuple[tuple[float, float, float, float], float] | None:
    """The one lens (K_norm, k1) of a run whose videos were all trained through the same camera (one video, or the
    same K and k1 for each; video_cameras.RunCameras), else None."""
    if cameras is None:
        return None
    lenses = {(tuple(round(float(x), 6) for x in v.K_norm), round(float(v.k1), 6)) for v in cameras.videos}
    return next(iter(lenses)) if len(lenses) == 1 else None


def shard_lens(config, shard, trained=None, one_lens=None) -> tuple[tuple[float, float, float, float], float] | None:
    """The lens (K_norm, k1) a shard's frames are undistorted with before the model sees them, as the trainer does
    (data/datasets.py): the run's own camera of the video where it trained on it (`trained`, video_cameras.VideoK),
    else the data's calibration (--camera given) or the shard's determined self-calibration (--camera video), else
    the run's one lens (`one_lens`, run_lens: held-out video of the camera it trained on); None (frames as stored)
    where that lens is a pinhole, for --lens pinhole and for the camera net."""
    m = config.model
    if m.camera == "net" or m.lens == "pinhole":
        return None
    cam = shard.video_camera or {}
    if trained is not None:
        lens = (tuple(trained.K_norm), float(trained.k1))
    elif m.camera == "given" and shard.metadata_K is not None:
        lens = (shard.metadata_K, float(shard.metadata_k1))
    elif m.camera == "video" and cam.get("status") == "determined":
        lens = (camera_K(cam, shard.size), float(cam.get("k1") or 0.0) if cam.get("lens") == "radial" else 0.0)
    else:
        lens = one_lens
    return lens if lens is not None and lens[1] else None


def _undistorter(lens, size: tuple[int, int]):
    """A function (image, interpolation) -> the image undistorted with lens (shard_lens), or as it is for None."""
    if lens is None:
        return lambda img, interpolation=None: img

    (fx, _, cx, cy), k1 = lens
    w, h = size
    maps = undistortion_maps((w, h), fx * w, cx * w, cy * h, k1)
    return lambda img, interpolation=cv2.INTER_LINEAR: undistort_image(img, maps, interpolation)


def _shard_depth(loaded: LoadedModel, path: Path, frames, progress, batch_size: int, lens=None) -> tuple[list, list]:
    """Every frame of a shard through the model, frames and ground truth undistorted with lens (shard_lens; depth
    along the optical axis stays the same for the same ray): (ground-truth depths, predictions at their size)."""
    with ShardReader(path) as r:
        depth = r.array("depth")
        size = r.size
    undistort = _undistorter(lens, size)
    gts, preds = [], []
    for (disp, _), gt in zip(predict_disparity(loaded, (undistort(f) for f in frames), batch_size), depth):
        gt = undistort(gt, cv2.INTER_NEAREST)
        gts.append(gt)
        preds.append(disp_to_gt_size(disp, *gt.shape))
        if progress:
            progress(1)
    return gts, preds


def depth_on_datasets(loaded: LoadedModel, datasets, batch_size: int = 8, cameras=None) -> dict:
    """Median-scaled depth metrics (1e-3 < gt < 80, no crop) over every frame of the datasets' shards that carry depth:
    the trainer's validation (cameras: the run's, video_cameras.RunCameras), the same measure as `eval shards`;
    ValueError when no frame has ground truth."""
    gts, preds = [], []
    for ds in datasets:
        for shard in ds.shards if ds.has_depth else []:
            with ShardReader(shard.path) as r:
                frames = r.frames()
            lens = shard_lens(loaded.config, shard, None, run_lens(cameras))
            g, p = _shard_depth(loaded, shard.path, frames, None, batch_size, lens)
            gts += g
            preds += p
    return evaluate_depth(gts, preds, median_scaling=True, garg_crop=False)


def shards(
    loaded: LoadedModel, data: list[str], progress: Callable[[int], None] | None = None, batch_size: int = 8
) -> dict:
    """Depth (median scaled, 1e-3 < gt < 80, no crop), ATE and intrinsics against shards that carry ground truth, each
    video's frames and ground truth undistorted as the trainer undistorts them (shard_lens; "k1" lists each lens). The
    intrinsics: the camera net's over frame pairs (--camera net), else for each video the K the run trained it with
    (its cameras.json) or, for a video it did not train on, the shard's self-calibration ("source" says which)."""
    paths = resolve_data(data)
    out = {"datasets": {}, **describe(loaded)}
    for name, root in paths.items():
        ds = open_dataset(name, root)
        if not ds.has_depth:
            raise DataError(
                f"dataset '{name}' has no ground-truth depth in its shards (only synthetic shards do); use eval kitti-*"
            )
        gts, preds, ates, ks, refs, calibrated, found, bends = [], [], [], [], [], [], set(), []
        net = loaded.config.model.camera == "net"
        cams = None if net else loaded.run_cameras()
        for shard in ds.shards:
            cam = shard.video_camera
            trained = cams.find(shard.path.stem) if cams is not None else None
            if trained is not None:  # a video the run trained on: the K it trained with (self-calibrated, pooled, ...)
                calibrated.append(trained.K_norm)
                found.add("run")
            elif cam and cam.get("status") == "determined":
                calibrated.append(camera_K(cam, shard.size))
                found.add("self-calibration")
            lens = shard_lens(loaded.config, shard, trained, run_lens(cams))
            bends.append(0.0 if lens is None else lens[1])
            undistort = _undistorter(lens, shard.size)
            with ShardReader(shard.path) as r:
                frames = r.frames()
                seg = r.array("segment")
                pose = r.array("pose") if r.has("pose") else None
                ref = r.intrinsics
            g, p = _shard_depth(loaded, shard.path, frames, progress, batch_size, lens)
            frames = [undistort(f) for f in frames]
            gts += g
            preds += p
            for s in np.unique(seg):
                idx = np.nonzero(seg == s)[0]
                if len(idx) < 2:
                    continue
                T, kn = predict_pairs(loaded, [frames[i] for i in idx], batch_size)
                ks.append(kn)
                if pose is not None:
                    ates.append(ate_windows(T, local_from_global(pose[idx])))
            refs.append(ref)
        m = evaluate_depth(gts, preds, median_scaling=True, garg_crop=False)
        res = {
            **{k: m[k] for k in METRIC_KEYS},
            "scale_median": m.get("scale_median"),
            "scale_std": m.get("scale_std"),
            "n_images": m["n_images"],
            # the lens each video's frames and ground truth were undistorted with before the model saw them (0: none)
            "k1": [round(k, 4) for k in bends],
        }
        if ates:
            a = np.concatenate(ates)
            res["ate_mean"], res["ate_std"] = float(a.mean()), float(a.std())
        ref = refs[0] if refs and all(r == refs[0] for r in refs) else None
        if ks and net:  # the camera net's K over pairs
            res["intrinsics"] = intrinsics_summary(np.concatenate(ks), ref)
        elif calibrated:  # the K the run trained each video with, else the shard's self-calibration
            res["intrinsics"] = {**intrinsics_summary(np.array(calibrated), ref), "source": ", ".join(sorted(found))}
        out["datasets"][name] = res
    return out
