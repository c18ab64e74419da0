"""KITTI raw and odometry layouts, split lists, velodyne ground truth and `kitti prepare` into shards.

Raw: ROOT/DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt, ROOT/DATE/DATE_drive_XXXX_sync/image_02|03/data/FRAME.png|jpg,
.../velodyne_points/data/FRAME.bin; annotated depth: ROOT/data_depth_annotated/{train,val}/DRIVE/proj_depth/groundtruth/image_0X/FRAME.png.
Odometry: ROOT/sequences/XX/image_2|3/FRAME.png, ROOT/sequences/XX/calib.txt, ROOT/poses/XX.txt.
"""

from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from camless_wild.data.frames import CropPlan, apply_plan, encode_jpeg, plan_direct, plan_width_crop
from camless_wild.errors import DataError
from camless_wild.geometry import adjust_intrinsics

SIDES = {"l": 2, "r": 3}
SPLITS = {
    "eigen": "eigen/test_files.txt",
    "eigen_benchmark": "eigen_benchmark/test_files.txt",
    "eigen_zhou": "eigen_zhou/train_files.txt",
    "eigen_zhou_val": "eigen_zhou/val_files.txt",
    "odom": "odom/train_files.txt",
    "odom_val": "odom/val_files.txt",
    "odom_09": "odom/test_files_09.txt",
    "odom_10": "odom/test_files_10.txt",
}


@dataclass(frozen=True)
class SplitLine:
    folder: str  # DATE/DRIVE for raw, or the 2-digit sequence for odometry
    frame: int
    cam: int  # 2 (left colour) or 3 (right colour)

    @property
    def date(self) -> str:
        return self.folder.split("/")[0]

    @property
    def drive(self) -> str:
        return self.folder.split("/")[-1]


def split_file(name_or_path: str) -> Path:
    if name_or_path in SPLITS:
        ref = resources.files("camless_wild.manifests") / "kitti" / SPLITS[name_or_path]
        return Path(str(ref))
    p = Path(name_or_path)
    if not p.is_file():
        raise DataError(f"split '{name_or_path}' is neither a known split ({', '.join(SPLITS)}) nor an existing file")
    return p


_SFM = re.compile(r"^(?P<folder>[^ ]+?)/image_0(?P<cam>[23])/data/(?P<frame>\d+)\.(png|jpg)$")


def read_split(name_or_path: str) -> list[SplitLine]:
    """monodepth2 lines `DATE/DRIVE FRAME l|r`, SfMLearner lines `DATE/DRIVE/image_02/data/FRAME.png`, odometry `SEQ FRAME l|r`."""
    path = split_file(name_or_path)
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = _SFM.match(line)
        if m:
            out.append(SplitLine(m["folder"], int(m["frame"]), int(m["cam"])))
            continue
        parts = line.split()
        try:
            folder, frame = parts[0], int(parts[1])
            side = parts[2] if len(parts) > 2 else "l"
            cam = SIDES[side]
        except (IndexError, ValueError, KeyError):
            raise DataError(f"{path}:{n}: cannot read split line '{line}' (want 'DATE/DRIVE FRAME l|r')") from None
        if folder.isdigit():
            folder = f"{int(folder):02d}"
        out.append(SplitLine(folder, frame, cam))
    if not out:
        raise DataError(f"split {path} names no frames")
    return out


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """KITTI `key: numbers` calibration files -> arrays (non-numeric values skipped)."""
    if not path.is_file():
        raise DataError(f"calibration file {path} is missing; KITTI raw needs DATE/calib_cam_to_cam.txt and calib_velo_to_cam.txt")
    data = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        try:
            data[key.strip()] = np.array([float(x) for x in value.split()])
        except ValueError:
            pass
    return data


def raw_intrinsics(calib_dir: Path, cam: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """Rectified K (3x3, pixels) of camera `cam` and the image size (W, H) from calib_cam_to_cam.txt."""
    c = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    P = c[f"P_rect_0{cam}"].reshape(3, 4)
    w, h = (int(round(v)) for v in c[f"S_rect_0{cam}"])
    return P[:, :3].copy(), (w, h)


def normalise_K(K: np.ndarray, size: tuple[int, int]) -> tuple[float, float, float, float]:
    w, h = size
    return (float(K[0, 0] / w), float(K[1, 1] / h), float(K[0, 2] / w), float(K[1, 2] / h))


def load_velodyne(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"velodyne scan {path} is missing")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    pts = pts.astype(np.float64)
    pts[:, 3] = 1.0
    return pts


def velodyne_depth(calib_dir: Path, velo_path: Path, cam: int = 2, depth: str = "velodyne_x") -> np.ndarray:
    """Eigen ground truth (METHOD.md section 5, the monodepth2/devkit convention) at the original image size.

    Points behind the camera (velodyne x < 0) dropped; P_rect_0cam * R_rect_00 * T_velo_cam; pixel = round(u) - 1;
    nearest point per pixel; depth = velodyne x (`depth="velodyne_x"`, the published protocol) or camera z (`"camera_z"`).
    """
    c2c = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    v2c = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo2cam = np.eye(4)
    velo2cam[:3, :3] = v2c["R"].reshape(3, 3)
    velo2cam[:3, 3] = v2c["T"]
    R_rect = np.eye(4)
    R_rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    P = c2c[f"P_rect_0{cam}"].reshape(3, 4)
    w, h = (int(round(v)) for v in c2c[f"S_rect_0{cam}"])
    velo = load_velodyne(velo_path)
    velo = velo[velo[:, 0] >= 0]
    proj = (P @ R_rect @ velo2cam @ velo.T).T
    uv = proj[:, :2] / proj[:, 2:3]
    if depth == "velodyne_x":
        z = velo[:, 0]
    elif depth == "camera_z":
        z = (R_rect @ velo2cam @ velo.T).T[:, 2]
    else:
        raise ValueError(depth)
    u = np.round(uv[:, 0]).astype(np.int64) - 1
    v = np.round(uv[:, 1]).astype(np.int64) - 1
    ok = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, z = u[ok], v[ok], z[ok]
    out = np.full((h, w), np.inf)
    np.minimum.at(out, (v, u), z)  # the nearest point wins where several land on one pixel
    out[~np.isfinite(out)] = 0.0
    out[out < 0] = 0.0
    return out.astype(np.float32)


def read_depth_png(path: Path) -> np.ndarray:
    """KITTI depth-benchmark PNG: uint16, depth = value / 256, 0 = invalid."""
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if img is None or img.dtype != np.uint16:
        raise DataError(f"{path} is not a 16-bit KITTI depth PNG")
    return (img.astype(np.float32) / 256.0)


class KittiRaw:
    """Paths inside a KITTI raw root."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"KITTI root {self.root} does not exist; pass the folder that holds the DATE folders (e.g. 2011_09_26)")

    def drive_dir(self, line: SplitLine) -> Path:
        return self.root / line.folder

    def image(self, folder: str, frame: int, cam: int) -> Path | None:
        base = self.root / folder / f"image_0{cam}" / "data"
        for ext in (".png", ".jpg"):
            p = base / f"{frame:010d}{ext}"
            if p.is_file():
                return p
        return None

    def frames_available(self, folder: str, cam: int) -> dict[int, Path]:
        base = self.root / folder / f"image_0{cam}" / "data"
        out = {}
        if base.is_dir():
            for p in base.iterdir():
                if p.suffix in (".png", ".jpg") and p.stem.isdigit():
                    out.setdefault(int(p.stem), p)
        return out

    def velodyne(self, line: SplitLine) -> Path:
        return self.root / line.folder / "velodyne_points" / "data" / f"{line.frame:010d}.bin"

    def calib_dir(self, line: SplitLine) -> Path:
        return self.root / line.date

    def annotated(self, line: SplitLine) -> Path | None:
        for sub in ("train", "val"):
            p = (self.root / "data_depth_annotated" / sub / line.drive / "proj_depth" / "groundtruth" / f"image_0{line.cam}"
                 / f"{line.frame:010d}.png")
            if p.is_file():
                return p
        return None

    def timestamps(self, folder: str, cam: int) -> list[float] | None:
        p = self.root / folder / f"image_0{cam}" / "timestamps.txt"
        if not p.is_file():
            return None
        out = []
        for line in p.read_text().splitlines():
            try:
                hms = line.strip().split(" ")[1]
                hh, mm, ss = hms.split(":")
                out.append(int(hh) * 3600 + int(mm) * 60 + float(ss))
            except (IndexError, ValueError):
                return None
        return out


class KittiOdometry:
    """Paths inside a KITTI odometry root (sequences/XX/image_2, calib.txt, poses/XX.txt)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise DataError(f"{self.root} is not a KITTI odometry root (no sequences/ folder)")

    def image(self, seq: str, frame: int, cam: int = 2) -> Path | None:
        for ext in (".png", ".jpg"):
            p = self.root / "sequences" / f"{int(seq):02d}" / f"image_{cam}" / f"{frame:06d}{ext}"
            if p.is_file():
                return p
        return None

    def intrinsics(self, seq: str, cam: int = 2) -> np.ndarray:
        c = read_calib_file(self.root / "sequences" / f"{int(seq):02d}" / "calib.txt")
        return c[f"P{cam}"].reshape(3, 4)[:, :3].copy()

    def poses(self, seq: str) -> np.ndarray:
        return read_poses(self.root / "poses" / f"{int(seq):02d}.txt")


def read_poses(path: Path) -> np.ndarray:
    """KITTI odometry poses: one row-major 3x4 cam-to-world matrix a line -> [N, 4, 4]."""
    if not path.is_file():
        raise DataError(f"poses file {path} is missing")
    a = np.loadtxt(path, dtype=np.float64).reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :] = a
    return out


def make_plan(resize: str, src_w: int, src_h: int, out_w: int, out_h: int) -> CropPlan:
    if resize == "direct":
        return plan_direct(src_w, src_h, out_w, out_h)
    if resize == "crop":
        plan = plan_width_crop(src_w, src_h, out_w, out_h)
        if plan is None:
            raise DataError(f"a {src_w}x{src_h} image cannot fill a {out_w}x{out_h} crop at width {out_w}; use --resize direct")
        return plan
    raise DataError(f"--resize must be crop or direct, not '{resize}'")


def segments_of(indices: list[int]) -> list[list[int]]:
    """Sorted frame indices -> runs of consecutive indices."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


@dataclass
class DriveJob:
    folder: str
    cam: int
    targets: list[int]


def plan_prepare(kitti: KittiRaw, lines: list[SplitLine]) -> list[DriveJob]:
    """Group split lines per (drive, camera); a clear error when drives named by the split are missing."""
    groups: dict[tuple[str, int], list[int]] = {}
    for ln in lines:
        groups.setdefault((ln.folder, ln.cam), []).append(ln.frame)
    missing = sorted({f for (f, c) in groups if not (kitti.root / f / f"image_0{c}" / "data").is_dir()})
    if missing:
        raise DataError(f"{len(missing)} of {len({f for f, _ in groups})} drives named by the split are missing under {kitti.root}: "
                        f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}; download them or use a split file that "
                        f"lists only the drives you have")
    return [DriveJob(f, c, sorted(set(t))) for (f, c), t in sorted(groups.items())]


def prepare_drive(kitti_root: str, job: DriveJob, out: str, resize: str, width: int, height: int, split_name: str) -> dict:
    """One shard for one drive and camera: targets with both neighbours, stored as segments of consecutive frames."""
    from camless_wild.data.ingest import SHARD_DIR
    from camless_wild.data.shards import ShardWriter

    cv2.setNumThreads(1)
    t0 = time.time()
    kitti = KittiRaw(Path(kitti_root))
    avail = kitti.frames_available(job.folder, job.cam)
    kept_targets = [t for t in job.targets if t - 1 in avail and t in avail and t + 1 in avail]
    skipped = len(job.targets) - len(kept_targets)
    needed = sorted({i for t in kept_targets for i in (t - 1, t, t + 1)})
    name = f"{job.folder.split('/')[-1]}_{job.cam:02d}"
    uid = hashlib.sha1(f"kitti:{job.folder}:{job.cam}".encode()).hexdigest()[:16]
    row = {"uid": uid, "source": f"{job.folder} image_0{job.cam}", "name": name, "n_targets": len(job.targets),
           "n_kept_targets": len(kept_targets), "n_skipped": skipped, "n_frames": len(needed), "shard": ""}
    if not needed:
        row["seconds"] = time.time() - t0
        return row
    K, size = raw_intrinsics(kitti.root / job.folder.split("/")[0], job.cam)
    first = cv2.imread(str(avail[needed[0]]), cv2.IMREAD_COLOR)
    src_h, src_w = first.shape[:2]
    plan = make_plan(resize, src_w, src_h, width, height)
    norm = adjust_intrinsics(normalise_K(K, (src_w, src_h)), (src_w, src_h), plan.scale, plan.crop)
    stamps = kitti.timestamps(job.folder, job.cam)
    attrs = {"source": str(kitti.root / job.folder), "uid": uid, "kind": "kitti", "fps": 10.0, "source_size": [src_w, src_h],
             "crop": list(plan.crop), "resize_scale": plan.scale[0], "resize_scale_xy": list(plan.scale), "resize": resize,
             "resized_size": [plan.resized_w, plan.resized_h], "intrinsics_normalized": list(norm),
             "intrinsics_source_normalized": list(normalise_K(K, (src_w, src_h))), "split": split_name, "camera": job.cam,
             "drive": job.folder, "n_targets": len(job.targets), "n_skipped_targets": skipped}
    path = Path(out) / SHARD_DIR / f"{name}.h5"
    writer = ShardWriter(path, attrs)
    targets = set(kept_targets)
    is_target = []
    try:
        for run in segments_of(needed):
            jpegs, ts = [], []
            for i in run:
                img = first if i == needed[0] else cv2.imread(str(avail[i]), cv2.IMREAD_COLOR)
                if img is None:
                    raise DataError(f"{avail[i]} cannot be read as an image; re-extract that drive")
                if img.shape[:2] != (src_h, src_w):
                    raise DataError(f"{avail[i]} is {img.shape[1]}x{img.shape[0]}, unlike the drive's {src_w}x{src_h}")
                jpegs.append(encode_jpeg(apply_plan(img, plan)))
                ts.append(stamps[i] if stamps and i < len(stamps) else i / 10.0)
                is_target.append(i in targets)
            writer.add_segment(jpegs, ts, list(run), [float("nan")] * len(run))
        writer.add_dataset("is_target", np.array(is_target, dtype=np.uint8))
        writer.commit({"seconds": time.time() - t0})
    except BaseException:
        writer.abort()
        raise
    row["shard"] = str(Path(SHARD_DIR) / path.name)
    row["seconds"] = time.time() - t0
    return row


def prepare(root: Path, split: str, out: Path, resize: str = "crop", size: tuple[int, int] = (640, 192), workers: int = 1,
            force: bool = False, on_done=None) -> tuple[list[dict], dict]:
    """`camless kitti prepare`: one shard per drive and camera under out/shards, plus manifest.csv and stats.json."""
    from camless_wild.data.ingest import SHARD_DIR
    from camless_wild.data.manifest import ManifestRow, write_manifest, write_stats
    from camless_wild.data.shards import read_attrs, validate_shard

    kitti = KittiRaw(root)
    lines = read_split(split)
    if any(ln.folder.isdigit() for ln in lines):
        raise DataError(f"split {split} is an odometry split; kitti prepare reads KITTI raw drives (DATE/DRIVE lines)")
    jobs = plan_prepare(kitti, lines)
    out = Path(out)
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    for p in (out / SHARD_DIR).glob("*.h5.tmp"):
        p.unlink()
    t0 = time.time()
    w, h = size
    split_name = split if split in SPLITS else Path(split).name
    rows: list[dict] = []
    todo = []
    for job in jobs:
        name = f"{job.folder.split('/')[-1]}_{job.cam:02d}"
        p = out / SHARD_DIR / f"{name}.h5"
        if not force and p.exists() and validate_shard(p):
            a = read_attrs(p)
            if a.get("split") == split_name and a.get("resize") == resize and list(a.get("crop", []))[2:] == [w, h]:
                rows.append({"uid": a["uid"], "source": f"{job.folder} image_0{job.cam}", "name": name, "n_targets": a["n_targets"],
                             "n_kept_targets": a["n_targets"] - a["n_skipped_targets"], "n_skipped": a["n_skipped_targets"],
                             "n_frames": a["n_frames"], "shard": str(Path(SHARD_DIR) / p.name), "seconds": 0.0})
                if on_done:
                    on_done(rows[-1])
                continue
        todo.append(job)
    args = (str(kitti.root),)
    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(prepare_drive, *args, job, str(out), resize, w, h, split_name) for job in todo]
            for f in as_completed(futs):
                rows.append(f.result())
                if on_done:
                    on_done(rows[-1])
    else:
        for job in todo:
            rows.append(prepare_drive(*args, job, str(out), resize, w, h, split_name))
            if on_done:
                on_done(rows[-1])
    rows.sort(key=lambda r: r["name"])
    mrows = [ManifestRow(uid=r["uid"], source=r["source"], status="ok" if r["shard"] else "too_short",
                         error="" if r["shard"] else f"none of {r['n_targets']} targets has both neighbour frames",
                         attempts=1, n_decoded=r["n_frames"], n_kept=r["n_frames"],
                         n_segments=0, shard=r["shard"], seconds=r.get("seconds", 0.0)) for r in rows]
    for mr, r in zip(mrows, rows):
        if r["shard"]:
            mr.n_segments = int(read_attrs(out / r["shard"])["n_segments"])
    write_manifest(out / "manifest.csv", mrows)
    stats = write_stats(out / "stats.json", mrows, {"kind": "kitti", "split": split_name, "resize": resize, "size": [w, h]},
                        time.time() - t0)
    stats["n_targets"] = sum(r["n_targets"] for r in rows)
    stats["n_skipped_targets"] = sum(r["n_skipped"] for r in rows)
    return rows, stats


def export_gt(root: Path, split: str, out: Path, source: str = "auto", skip_missing: bool = False,
              progress=None) -> dict:
    """`camless kitti export-gt`: ground truth depth per split line into an npz (depth_00000, ... at original size).

    source: velodyne (Eigen, depth = velodyne x), annotated (improved ground truth PNGs) or auto (annotated for the
    eigen_benchmark split, velodyne otherwise).
    """
    from camless_wild.data.shards import atomic_replace

    kitti = KittiRaw(root)
    lines = read_split(split)
    if source == "auto":
        source = "annotated" if split == "eigen_benchmark" else "velodyne"
    if source not in ("velodyne", "annotated"):
        raise DataError(f"ground truth source must be velodyne, annotated or auto, not '{source}'")
    missing = []
    for ln in lines:
        need = [kitti.velodyne(ln), kitti.calib_dir(ln) / "calib_cam_to_cam.txt"] if source == "velodyne" else [kitti.annotated(ln)]
        if any(p is None or not Path(p).is_file() for p in need):
            missing.append(ln)
    if missing and not skip_missing:
        first = [str(kitti.velodyne(m) if source == "velodyne" else f"{m.folder} {m.frame:010d} image_0{m.cam}") for m in missing[:3]]
        raise DataError(f"{len(missing)} of {len(lines)} split frames have no {source} ground truth under {kitti.root} "
                        f"(first: {', '.join(first)}); add the files or pass --skip-missing")
    skip = set(missing)
    arrays: dict[str, np.ndarray] = {}
    files = []
    for i, ln in enumerate(x for x in lines if x not in skip):
        if source == "velodyne":
            d = velodyne_depth(kitti.calib_dir(ln), kitti.velodyne(ln), ln.cam)
        else:
            d = read_depth_png(kitti.annotated(ln))
        arrays[f"depth_{i:05d}"] = d
        files.append(f"{ln.folder} {ln.frame:010d} {'l' if ln.cam == 2 else 'r'}")
        if progress:
            progress(1)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays, files=np.array(files), source=np.array(source), split=np.array(str(split)))
    atomic_replace(tmp, out)
    return {"n_images": len(files), "n_skipped": len(missing), "source": source, "out": str(out)}


def load_gt(path: Path) -> tuple[list[np.ndarray], list[str]]:
    """Ground truth written by export_gt (also reads monodepth2's gt_depths.npz `data` arrays)."""
    if not Path(path).is_file():
        raise DataError(f"ground truth file {path} does not exist; make it with camless kitti export-gt")
    try:
        z = np.load(path, allow_pickle=False)
        if "data" in z.files:
            raise ValueError
        keys = sorted(k for k in z.files if k.startswith("depth_"))
        return [z[k] for k in keys], [str(x) for x in z["files"]]
    except ValueError:
        z = np.load(path, allow_pickle=True)  # monodepth2's object array; only for files the user points at
        data = z["data"]
        return [np.asarray(d, dtype=np.float32) for d in data], []
