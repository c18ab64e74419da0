"""KITTI ground truth: velodyne depth (the Eigen protocol), the annotated depth PNGs, and their export to / load from npz."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import cv2
import numpy as np

from camless_wild.data.kitti.layout import KittiRaw, read_calib_file, read_split
from camless_wild.errors import DataError
from camless_wild.io import atomic_replace
from camless_wild.options import GROUND_TRUTHS


def load_velodyne(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"velodyne scan {path} is missing")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    pts = pts.astype(np.float64)
    pts[:, 3] = 1.0
    return pts


def velodyne_depth(calib_dir: Path, velo_path: Path, cam: int = 2, depth: str = "velodyne_x") -> np.ndarray:
    """Eigen ground truth (docs/method.md section 5, the monodepth2/devkit convention) at the original image size.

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
    return img.astype(np.float32) / 256.0


def export_gt(
    root: Path, split: str, out: Path, source: str = "auto", skip_missing: bool = False, progress=None, on_total=None
) -> dict:
    """`camless kitti export-gt`: ground truth depth per split line into an npz (depth_00000, ... at original size).

    source: velodyne (Eigen, depth = velodyne x), annotated (improved ground truth PNGs) or auto (annotated for the
    eigen_benchmark split, velodyne otherwise).
    """

    kitti = KittiRaw(root)
    lines = read_split(split)
    if on_total:
        on_total(len(lines))
    if source == "auto":
        source = "annotated" if split == "eigen_benchmark" else "velodyne"
    if source not in GROUND_TRUTHS[1:]:
        raise DataError(f"ground truth source must be one of {', '.join(GROUND_TRUTHS)}, not '{source}'")
    missing = []
    for ln in lines:
        need = (
            [kitti.velodyne(ln), kitti.calib_dir(ln) / "calib_cam_to_cam.txt"]
            if source == "velodyne"
            else [kitti.annotated(ln)]
        )
        if any(p is None or not Path(p).is_file() for p in need):
            missing.append(ln)
    if missing and not skip_missing:
        first = [
            str(kitti.velodyne(m) if source == "velodyne" else f"{m.folder} {m.frame:010d} image_0{m.cam}")
            for m in missing[:3]
        ]
        raise DataError(
            f"{len(missing)} of {len(lines)} split frames have no {source} ground truth under {kitti.root} "
            f"(first: {', '.join(first)}); add the files or pass --skip-missing"
        )
    if len(missing) == len(lines):
        raise DataError(
            f"none of the {len(lines)} split frames has {source} ground truth under {kitti.root}; is it the KITTI raw "
            "root (the folder of the DATE folders), with the velodyne_points or the annotated depth unpacked?"
        )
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


_ARRAY_PICKLE = {  # what a pickled numpy object array of arrays needs, and nothing that could run code
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class _ArraysOnly(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ARRAY_PICKLE:
            raise pickle.UnpicklingError(f"{module}.{name}")
        return super().find_class(module, name)


def _object_arrays(path: Path, key: str) -> np.ndarray:
    """monodepth2's gt_depths.npz stores `data` as a pickled object array of depth maps. Read it with an unpickler that
    only rebuilds numpy arrays: a crafted file cannot run code."""
    with zipfile.ZipFile(path) as zf, zf.open(f"{key}.npy") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        _, _, dtype = read_header(f)
        if not dtype.hasobject:
            raise DataError(f"{path}: '{key}' is not an object array")
        try:
            return _ArraysOnly(f).load()
        except (pickle.UnpicklingError, AttributeError, EOFError, TypeError, ValueError) as e:
            raise DataError(
                f"{path} holds pickled objects other than depth arrays ({e}); it is not a ground-truth file "
                f"camless or monodepth2 wrote, so it is not read"
            ) from None


def load_gt(path: Path) -> tuple[list[np.ndarray], list[str]]:
    """Ground truth written by export_gt (also reads monodepth2's gt_depths.npz `data` arrays)."""
    if not Path(path).is_file():
        raise DataError(f"ground truth file {path} does not exist; make it with camless kitti export-gt")
    not_gt = DataError(f"{path} is not a ground-truth .npz (camless kitti export-gt, or monodepth2's gt_depths.npz)")
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError):
        raise not_gt from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise not_gt
    try:
        if "data" in z.files:
            raise ValueError
        keys = sorted(k for k in z.files if k.startswith("depth_"))
        return [z[k] for k in keys], [str(x) for x in z["files"]]
    except KeyError:
        raise not_gt from None
    except ValueError:
        data = _object_arrays(Path(path), "data")  # monodepth2's object array, without unpickling arbitrary objects
        return [np.asarray(d, dtype=np.float32) for d in data], []
