"""HDF5 shards: one file per source video or KITTI drive (DESIGN.md "Shard format").

Written to `<name>.h5.tmp`, fsynced, renamed. Datasets: frames (vlen uint8 JPEG), timestamp f8, source_index i8,
segment i4, motion f4. Attributes describe the source, the geometry and the filter.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from camless_wild import __version__
from camless_wild.errors import DataError

SCHEMA_VERSION = 1
KINDS = ("wild", "kitti", "synthetic")


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_replace(tmp: Path, final: Path) -> None:
    """fsync tmp, rename it over final, fsync the folder."""
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_dir(final.parent)


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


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
        vlen = h5py.vlen_dtype(np.uint8)
        self.d = {
            "frames": self.f.create_dataset("frames", (0,), maxshape=(None,), dtype=vlen, chunks=(chunk,)),
            "timestamp": self.f.create_dataset("timestamp", (0,), maxshape=(None,), dtype="f8", chunks=(1024,)),
            "source_index": self.f.create_dataset("source_index", (0,), maxshape=(None,), dtype="i8", chunks=(1024,)),
            "segment": self.f.create_dataset("segment", (0,), maxshape=(None,), dtype="i4", chunks=(1024,)),
            "motion": self.f.create_dataset("motion", (0,), maxshape=(None,), dtype="f4", chunks=(1024,)),
        }
        base = {"schema_version": SCHEMA_VERSION, "package_version": __version__}
        self.set_attrs({**base, **attrs})

    def set_attrs(self, attrs: dict) -> None:
        for k, v in attrs.items():
            if v is None:
                continue
            if isinstance(v, (dict, list)) and not (isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v)):
                v = json.dumps(v)
            self.f.attrs[k] = v

    def add_segment(self, jpegs: list[np.ndarray], timestamps: list[float], source_index: list[int], motion: list[float]) -> None:
        n = len(jpegs)
        if n == 0:
            return
        a, b = self.n, self.n + n
        for d in self.d.values():
            d.resize((b,))
        fr = self.d["frames"]
        for i, j in enumerate(jpegs):
            fr[a + i] = j
        self.d["timestamp"][a:b] = timestamps
        self.d["source_index"][a:b] = source_index
        self.d["segment"][a:b] = self.segments
        self.d["motion"][a:b] = motion
        self.n = b
        self.segments += 1

    def add_dataset(self, name: str, data: np.ndarray) -> None:
        """A per-frame dataset (first axis = frames), e.g. ground-truth depth or poses."""
        if len(data) != self.n:
            raise ValueError(f"{name}: {len(data)} rows for {self.n} frames")
        chunks = (1,) + tuple(data.shape[1:]) if data.ndim > 1 else None
        self.f.create_dataset(name, data=data, chunks=chunks, compression="gzip" if data.ndim > 2 else None, compression_opts=4 if data.ndim > 2 else None)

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


def read_attrs(path: Path) -> dict:
    """Attributes of a shard (JSON-encoded values decoded); DataError when unreadable."""
    try:
        with h5py.File(path, "r") as f:
            out = {}
            for k, v in f.attrs.items():
                if isinstance(v, bytes):
                    v = v.decode()
                if isinstance(v, str) and v[:1] in "[{":
                    try:
                        v = json.loads(v)
                    except ValueError:
                        pass
                elif isinstance(v, np.ndarray):
                    v = v.tolist()
                elif isinstance(v, np.generic):
                    v = v.item()
                out[k] = v
            return out
    except (OSError, KeyError) as e:
        raise DataError(f"shard {path} cannot be read ({e}); delete it and rerun the command that made it") from None


def validate_shard(path: Path, expected_frames: int | None = None) -> bool:
    """True when the shard opens, has all datasets of equal length and the recorded frame count."""
    try:
        with h5py.File(path, "r") as f:
            n = f.attrs.get("n_frames")
            lens = {len(f[k]) for k in ("frames", "timestamp", "source_index", "segment", "motion")}
            if n is None or lens != {int(n)}:
                return False
            return expected_frames is None or int(n) == int(expected_frames)
    except (OSError, KeyError):
        return False
