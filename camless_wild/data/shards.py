"""HDF5 shards, the one module that opens them: one file per source video or KITTI drive.

Written to `<name>.h5.tmp`, fsynced, renamed. Per-frame datasets: frames (vlen uint8 JPEG), timestamp f8, source_index
i8, segment i4, motion f4 (CORE); optional depth f4 [N, H, W], pose f8 [N, 4, 4] (camera to world), is_target u1
(OPTIONAL). Attributes describe the source, the geometry and the filter; `kind` is one of KINDS.

Schema 2 adds the video's self-calibrated camera (selfcalib.py), written after the frames by `write_camera`: the
attribute `video_camera` (JSON: status determined | undetermined, reason, size [W, H] of the stored frames, f_px,
f_norm = f / W, f_norm_spread, n_windows, n_agreeing, seconds, windows, engine; square pixels and the principal
point at the centre of the stored frames) and `video_camera_status`. A shard without it (schema 1, or ingest
--calibrate off) reads as `video_camera` None. `intrinsics_normalized` stays the calibration a dataset ships with
(KITTI, synthetic), which only evaluation and given-camera training read.

Schema 3 adds to the camera its lens (`lens` pinhole | radial, `k1` in normalised coordinates of the stored frames,
lens.py), its principal point (`principal_point` [cx, cy] in pixels of the stored frames, `principal_point_from`
refined | centre) and `decided_by` (windows | long reconstruction | whole-video reconstruction), with the long reconstruction's starts (`long`).
A schema-2 camera reads as a pinhole with its principal point at the centre. The dataset `static_mask` (uint8 [H, W],
written with the camera) marks what never moves in the video (static_mask.py).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import zlib
from pathlib import Path

import h5py
import numpy as np

from camless_wild import __version__
from camless_wild.errors import DataError
from camless_wild.io import atomic_replace

SCHEMA_VERSION = 3
STATIC_MASK = "static_mask"  # uint8 [H, W], 1 where the video never moves (schema 3; absent: nothing static)
VIDEO_CAMERA = "video_camera"  # the attribute holding the self-calibrated camera (schema 2; KITTI's `camera` is 2 or 3)
KINDS = ("wild", "kitti", "synthetic")
CORE = {"frames": None, "timestamp": "f8", "source_index": "i8", "segment": "i4", "motion": "f4"}  # None: vlen uint8
SHARD_DIR = "shards"  # DATASET/shards/<name>.h5 beside manifest.csv and stats.json
OPTIONAL = {"depth": "f4", "pose": "f8", "is_target": "u1"}
CHECKSUM = "crc32"  # u4 per frame: zlib.crc32 of the JPEG bytes (shards of schema 1 written before it have none)
ROOM_MARGIN = 1 << 20  # bytes kept free beyond a write's data, for HDF5's own metadata and the commit


def _fsize_limit() -> float:
    """The process's file size limit (RLIMIT_FSIZE), or infinity."""
    try:
        import resource
    except ImportError:  # not on Windows
        return float("inf")
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return float("inf") if soft == resource.RLIM_INFINITY else float(soft)


class ShardWriter:
    """Append frames segment by segment, then `commit()`; an uncommitted writer leaves no shard behind."""

    def __init__(self, path: Path, attrs: dict, chunk: int = 32):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.tmp.exists():
            self.tmp.unlink()
        self.f = h5py.File(self.tmp, "w", track_order=True)
        self.n = 0
        self.segments = 0
        self.written = 0  # bytes of data handed to HDF5 so far (_check_room)
        self.source_index: list[int] = []  # the stored frames' source frame numbers, for sidecar ground truth
        vlen = h5py.vlen_dtype(np.uint8)
        self.d = {
            "frames": self.f.create_dataset("frames", (0,), maxshape=(None,), dtype=vlen, chunks=(chunk,)),
            "timestamp": self.f.create_dataset("timestamp", (0,), maxshape=(None,), dtype="f8", chunks=(1024,)),
            "source_index": self.f.create_dataset("source_index", (0,), maxshape=(None,), dtype="i8", chunks=(1024,)),
            "segment": self.f.create_dataset("segment", (0,), maxshape=(None,), dtype="i4", chunks=(1024,)),
            "motion": self.f.create_dataset("motion", (0,), maxshape=(None,), dtype="f4", chunks=(1024,)),
            CHECKSUM: self.f.create_dataset(CHECKSUM, (0,), maxshape=(None,), dtype="u4", chunks=(1024,)),
        }
        base = {"schema_version": SCHEMA_VERSION, "package_version": __version__}
        self.set_attrs({**base, **attrs})

    def set_attrs(self, attrs: dict) -> None:
        if "kind" in attrs and attrs["kind"] not in KINDS:
            raise ValueError(f"shard kind must be one of {KINDS}, not {attrs['kind']!r}")
        for k, v in attrs.items():
            if v is None:
                continue
            if isinstance(v, (dict, list)) and not (
                isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v)
            ):
                v = json.dumps(v)
            self.f.attrs[k] = v

    def _check_room(self, nbytes: int) -> None:
        """Refuse, before HDF5 meets it, a write the file system would refuse (a full disk, a file size limit): after a
        failed write HDF5 can neither flush nor close the file, and crashes the process when it tries (h5py issues 914,
        2160). The OSError (ENOSPC or EFBIG) is the one the system would raise; the temp file stays whole, so abort()
        closes it."""
        self.written += nbytes
        need = nbytes + nbytes // 10 + ROOM_MARGIN
        if shutil.disk_usage(self.tmp.parent).free < need:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.tmp))
        if self.written + nbytes // 10 + ROOM_MARGIN > _fsize_limit():
            raise OSError(errno.EFBIG, os.strerror(errno.EFBIG), str(self.tmp))

    def add_segment(
        self, jpegs: list[np.ndarray], timestamps: list[float], source_index: list[int], motion: list[float]
    ) -> None:
        n = len(jpegs)
        if n == 0:
            return
        if not (len(timestamps) == len(source_index) == len(motion) == n):
            raise ValueError(
                f"a segment of {n} frames with {len(timestamps)} timestamps, {len(source_index)} indices, {len(motion)} motions"
            )
        self._check_room(sum(len(j) for j in jpegs) + 40 * n)
        a, b = self.n, self.n + n
        for d in self.d.values():
            d.resize((b,))
        blobs = np.empty(n, dtype=object)  # one vlen write for the segment (per-element writes cost 2x)
        for i, j in enumerate(jpegs):
            blobs[i] = j
        # write_direct: `d[a:b] = blobs` reads equal-length blobs as a 2-D array and refuses them
        self.d["frames"].write_direct(blobs, dest_sel=np.s_[a:b])
        self.d["timestamp"][a:b] = timestamps
        self.d["source_index"][a:b] = source_index
        self.d["segment"][a:b] = self.segments
        self.d["motion"][a:b] = motion
        self.d[CHECKSUM][a:b] = [zlib.crc32(memoryview(j)) for j in jpegs]
        self.n = b
        self.segments += 1
        self.source_index.extend(int(i) for i in source_index)

    def add_dataset(self, name: str, data: np.ndarray) -> None:
        """A per-frame dataset (first axis = frames), e.g. ground-truth depth or poses."""
        if name not in OPTIONAL:
            raise ValueError(f"unknown shard dataset {name!r}; the format has {', '.join(OPTIONAL)}")
        if len(data) != self.n:
            raise ValueError(f"{name}: {len(data)} rows for {self.n} frames")
        data = np.asarray(data, dtype=OPTIONAL[name])
        self._check_room(data.nbytes)
        chunks = (1,) + tuple(data.shape[1:]) if data.ndim > 1 else None
        self.f.create_dataset(
            name,
            data=data,
            chunks=chunks,
            compression="gzip" if data.ndim > 2 else None,
            compression_opts=4 if data.ndim > 2 else None,
        )

    def commit(self, attrs: dict | None = None) -> Path:
        if attrs:
            self.set_attrs(attrs)
        self.f.attrs["n_frames"] = self.n
        self.f.attrs["n_segments"] = self.segments
        self.f.flush()
        self.f.close()
        atomic_replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self.f.close()
        except Exception:
            pass
        self.tmp.unlink(missing_ok=True)


def _decode_attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except ValueError:
            return v
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


class ShardReader:
    """Read one shard: attributes, per-frame arrays, JPEG frames, optional ground truth.

    The file opens lazily and is reopened after pickling (h5py handles do not cross process boundaries), so one reader
    can live in a DataLoader dataset. Also a context manager: `with ShardReader(p) as r: ...` closes the file.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._attrs: dict | None = None
        self._crc = None  # the checksum dataset, False when the shard has none

    # -- file handling
    def _file(self) -> h5py.File:
        if self._f is None:
            try:
                self._f = h5py.File(self.path, "r")
            except (OSError, KeyError) as e:
                raise DataError(
                    f"shard {self.path} cannot be read ({e}); delete it and rerun the command that made it"
                ) from None
        return self._f

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        self._crc = None

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        d = dict(self.__dict__)
        d["_f"] = d["_crc"] = None
        return d

    # -- contents
    @property
    def attrs(self) -> dict:
        """Attributes with JSON-encoded values decoded."""
        if self._attrs is None:
            self._attrs = {k: _decode_attr(v) for k, v in self._file().attrs.items()}
        return self._attrs

    @property
    def n_frames(self) -> int:
        return len(self._file()["frames"])

    @property
    def kind(self) -> str:
        return str(self.attrs.get("kind", "wild"))

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the stored frames."""
        crop = self.attrs.get("crop", [0, 0, 0, 0])
        return int(crop[2]), int(crop[3])

    @property
    def intrinsics(self) -> tuple[float, float, float, float] | None:
        """Normalised (fx/W, fy/H, cx/W, cy/H) of the stored frames, where the shard knows them (KITTI, synthetic)."""
        k = self.attrs.get("intrinsics_normalized")
        return None if k is None else tuple(float(v) for v in k)

    @property
    def distortion(self) -> tuple[float, float]:
        """The lens (k1, k2) a dataset ships with beside its intrinsics (synthetic; (0, 0): a pinhole, or unknown)."""
        d = self.attrs.get("distortion")
        return (0.0, 0.0) if d is None else (float(d[0]), float(d[1]))

    @property
    def video_camera(self) -> dict | None:
        """The self-calibrated camera of the video (see the module docstring), None when the shard has none."""
        c = self.attrs.get(VIDEO_CAMERA)
        return c if isinstance(c, dict) else None

    @property
    def static_mask(self) -> np.ndarray | None:
        """[H, W] bool: the pixels that never move (a bonnet, an overlay; static_mask.py), None when the shard has none."""
        f = self._file()
        return f[STATIC_MASK][:].astype(bool) if STATIC_MASK in f else None

    def has(self, name: str) -> bool:
        return name in self._file()

    def array(self, name: str) -> np.ndarray:
        """A whole per-frame dataset (segment, timestamp, source_index, motion, is_target, depth, pose)."""
        return self._file()[name][:]

    def row(self, name: str, i: int) -> np.ndarray:
        return np.asarray(self._file()[name][i])

    def jpeg(self, i: int) -> np.ndarray:
        """The stored JPEG bytes of frame i, checked against the frame's checksum where the shard has one."""
        f = self._file()
        data = np.asarray(f["frames"][i], dtype=np.uint8)
        if self._crc is None:
            self._crc = f[CHECKSUM] if CHECKSUM in f else False
        if self._crc is not False and zlib.crc32(memoryview(data)) != int(self._crc[i]):
            raise DataError(
                f"frame {i} of {self.path} is damaged (its checksum does not match); re-create the shard "
                f"(camless ingest --force, or kitti prepare --force)"
            )
        return data

    def frame(self, i: int, rgb: bool = True) -> np.ndarray:
        """Frame i decoded, HxWx3 uint8 (RGB by default); DataError naming the shard and frame when it is damaged."""
        from camless_wild.data.frames import decode_jpeg  # lazy: spares importing cv2

        try:
            return decode_jpeg(self.jpeg(i), rgb=rgb)
        except ValueError:
            raise DataError(f"frame {i} of {self.path} is not a decodable JPEG; re-create the shard") from None

    def frames(self, rgb: bool = True) -> list[np.ndarray]:
        return [self.frame(i, rgb) for i in range(self.n_frames)]

    def valid(self, expected_frames: int | None = None) -> bool:
        """True when the shard opens, has all core datasets of the recorded length (and `expected_frames`, if given)."""
        try:
            f = self._file()
            n = f.attrs.get("n_frames")
            lens = {len(f[k]) for k in CORE}
            if n is None or lens != {int(n)}:
                return False
            return expected_frames is None or int(n) == int(expected_frames)
        except (DataError, OSError, KeyError):
            return False


def read_attrs(path: Path) -> dict:
    """Attributes of a shard (JSON-encoded values decoded); DataError when unreadable."""
    with ShardReader(path) as r:
        try:
            return dict(r.attrs)
        except (OSError, KeyError) as e:
            raise DataError(
                f"shard {path} cannot be read ({e}); delete it and rerun the command that made it"
            ) from None


def write_camera(path: Path, camera: dict, static_mask: np.ndarray | None = None) -> None:
    """Store a video's camera (and the static_mask [H, W] bool of what never moves in it, static_mask.py; None: nothing)
    in its committed shard: a copy gets them and is renamed over the shard, so a kill at any moment leaves the shard as
    it was or with the camera, never half-written."""

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    try:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            f.attrs[VIDEO_CAMERA] = json.dumps(camera)
            f.attrs[VIDEO_CAMERA + "_status"] = str(camera.get("status", ""))
            f.attrs["schema_version"] = SCHEMA_VERSION
            if STATIC_MASK in f:
                del f[STATIC_MASK]
            if static_mask is not None:
                f.create_dataset(STATIC_MASK, data=np.asarray(static_mask, np.uint8), compression="gzip")
        atomic_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def validate_shard(path: Path, expected_frames: int | None = None) -> bool:
    """True when the shard opens, has all core datasets of equal length and the recorded frame count."""
    with ShardReader(path) as r:
        return r.valid(expected_frames)


def list_shards(folder: Path) -> list[Path]:
    """The committed shards of a dataset folder (DATASET/shards/*.h5), sorted."""
    return sorted((Path(folder) / SHARD_DIR).glob("*.h5"))
