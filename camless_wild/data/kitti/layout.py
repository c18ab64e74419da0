"""KITTI layouts: split lists, calibration files, and the paths inside raw and odometry roots.

Raw: ROOT/DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt, ROOT/DATE/DATE_drive_XXXX_sync/image_02|03/data/FRAME.png|jpg,
.../velodyne_points/data/FRAME.bin; annotated depth: ROOT/data_depth_annotated/{train,val}/DRIVE/proj_depth/groundtruth/image_0X/FRAME.png.
Odometry: ROOT/sequences/XX/image_2|3/FRAME.png, ROOT/sequences/XX/calib.txt, ROOT/poses/XX.txt.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from camless_wild.errors import DataError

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
        raise DataError(
            f"calibration file {path} is missing; KITTI raw needs DATE/calib_cam_to_cam.txt and calib_velo_to_cam.txt"
        )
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


class KittiRaw:
    """Paths inside a KITTI raw root."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(
                f"KITTI root {self.root} does not exist; pass the folder that holds the DATE folders (e.g. 2011_09_26)"
            )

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
            p = (
                self.root
                / "data_depth_annotated"
                / sub
                / line.drive
                / "proj_depth"
                / "groundtruth"
                / f"image_0{line.cam}"
                / f"{line.frame:010d}.png"
            )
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
