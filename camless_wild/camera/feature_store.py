"""The frames of one video in one COLMAP database, for every reconstruction of its self-calibration: each frame is
imported once (so image ids are fixed before any extraction: then COLMAP's multi-threaded SIFT extraction gives the same
features every time), its features extracted once, and each pair of frames matched once, when a reconstruction first
asks for them. The windows and the long reconstruction (selfcalib.py) map subsets of the same database.

One camera for all frames: COLMAP's SIMPLE_RADIAL (f, cx, cy, k), whose k is lens.py's k1.
"""

from __future__ import annotations

import shutil
import threading
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from camless_wild.camera import colmap
from camless_wild.camera.descriptor_matching import match_descriptors
from camless_wild.camera.lens import undistort

MAX_FEATURES = 2048  # SIFT features per frame (640x192 frames rarely have more that survive matching)
MATCHERS = ("exact", "colmap")
OVERLAP = 10  # each frame is matched with the next OVERLAP, and (COLMAP's quadratic overlap) the 2^j-th next ones


def sequential_pairs(
    frames: Sequence[int], overlap: int = OVERLAP, offsets: Sequence[int] | None = None
) -> list[tuple[int, int]]:
    """COLMAP's sequential pairing of frames in time order: each with the next 1..overlap and the 2^j-th next
    (j < overlap), as pairs of frame numbers; offsets: each with the k-th next for k in offsets instead."""
    if offsets is None:
        offsets = sorted(set(range(1, overlap + 1)) | {2**j for j in range(overlap)})
    n = len(frames)
    return [(frames[a], frames[a + k]) for a in range(n) for k in offsets if a + k < n]


def undistort_keypoints(
    keypoints: np.ndarray, size: tuple[int, int], f_px: float, pp: tuple[float, float], k1: float
) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP keypoints [N, 2 + k] (x, y with the top-left corner at 0: pixel centres at +0.5; then the affine shape)
    seen through the lens -> (those that land inside the frame of `size` once undistorted, with x, y undistorted and
    the shape as it was; the index [M] of each kept one)."""
    w, h = size
    kp = np.asarray(keypoints, np.float64)
    xu, yu = undistort((kp[:, 0] - 0.5 - pp[0]) / f_px, (kp[:, 1] - 0.5 - pp[1]) / f_px, k1)
    u, v = xu * f_px + pp[0] + 0.5, yu * f_px + pp[1] + 0.5
    keep = np.flatnonzero((u >= 0) & (u <= w) & (v >= 0) & (v <= h))
    out = kp[keep].copy()
    out[:, 0], out[:, 1] = u[keep], v[keep]
    return out.astype(np.float32), keep


class FrameStore:
    """jpegs(i): the JPEG bytes of stored frame i, of `size` (W, H); `frames`: every frame any reconstruction may use;
    mask [H, W] bool: where no feature is taken (what never moves); matcher: one of MATCHERS, "exact"
    (descriptor_matching.py: the same matches every time) or "colmap" (COLMAP's own CPU matcher: approximate, the plain
    anchor's). Use as a context manager (the work folder goes at the end)."""

    def __init__(
        self,
        jpegs: Callable[[int], bytes],
        size: tuple[int, int],
        frames: Iterable[int],
        threads: int = 2,
        mask: np.ndarray | None = None,
        matcher: str = "exact",
    ):
        if matcher not in MATCHERS:
            raise ValueError(f"matcher {matcher!r}: expected one of {', '.join(MATCHERS)}")
        self._state(colmap.load_pycolmap(), size, threads, frames, matcher)
        self.images = self.work / "images"
        self.images.mkdir()
        for i in self.frames:
            (self.images / self.name(i)).write_bytes(bytes(jpegs(i)))
        w, h = size
        reader = self.pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        # no camera parameters at import: without a focal length prior COLMAP verifies pairs uncalibrated (fundamental
        # matrices); with one (a prior of 0.7 W) it verified them calibrated, and a window of the acceptance street
        # registered 8 of 30 frames where it had registered all 30. Each mapping sets its start (sfm.map_frames).
        if mask is not None and mask.any():  # no features where the video never moves (static_mask.py)
            import cv2  # lazy: spares importing cv2

            masks = self.work / "masks"
            masks.mkdir()
            keep = np.where(mask, 0, 255).astype(np.uint8)  # COLMAP: no features where its mask is 0
            for i in self.frames:
                cv2.imwrite(str(masks / f"{self.name(i)}.png"), keep)
            reader.mask_path = str(masks)
        self.reader = reader
        self.pycolmap.Database.open(self.db).close()
        with colmap.quiet_native_stderr():
            self.pycolmap.import_images(
                self.db, self.images, self.pycolmap.CameraMode.SINGLE, [self.name(i) for i in self.frames], reader
            )

    def _state(self, pycolmap, size: tuple[int, int], threads: int, frames: Iterable[int], matcher: str) -> None:
        """What every store holds: its own work folder and database path, nothing extracted or matched yet."""
        self.pycolmap = pycolmap
        self.size = size
        self.threads = max(1, threads)
        self.frames = sorted(set(frames))
        self.work = colmap.work_folder()
        self.db = self.work / "features.db"
        self._extracted: set[int] = set()
        self._matched: set[tuple[int, int]] = set()
        self._lock = threading.Lock()
        self._db_lock = threading.Lock()
        self._copies = 0
        self.matcher = matcher

    @staticmethod
    def name(i: int) -> str:
        return f"{i:06d}.jpg"

    def extract(self, frames: Iterable[int]) -> None:
        """SIFT features of the given frames that have none yet."""
        todo = [self.name(i) for i in sorted(set(frames) - self._extracted)]
        if not todo:
            return
        pc = self.pycolmap
        extraction = pc.FeatureExtractionOptions()
        extraction.num_threads = self.threads
        extraction.sift.max_num_features = MAX_FEATURES
        with colmap.quiet_native_stderr():
            pc.extract_features(
                self.db,
                self.images,
                image_names=todo,
                camera_mode=pc.CameraMode.SINGLE,
                reader_options=self.reader,
                extraction_options=extraction,
                device=pc.Device.cpu,
            )
        self._extracted |= set(frames)

    def match(self, pairs: Iterable[tuple[int, int]]) -> None:
        """Match and verify the given pairs of frames that are not matched yet (their features first); one caller at a
        time (the windows' threads may ask at once)."""
        with self._db_lock:
            self._match(pairs)

    def _match(self, pairs: Iterable[tuple[int, int]]) -> None:
        todo = sorted({(min(a, b), max(a, b)) for a, b in pairs} - self._matched)
        if not todo:
            return
        self.extract({i for p in todo for i in p})
        pc = self.pycolmap
        listing = self.work / "pairs.txt"
        listing.write_text("".join(f"{self.name(a)} {self.name(b)}\n" for a, b in todo))
        matching = pc.FeatureMatchingOptions()
        matching.num_threads = self.threads
        pairing = pc.ImportedPairingOptions()
        pairing.match_list_path = str(listing)
        verification = pc.TwoViewGeometryOptions()
        verification.ransac.random_seed = colmap.SEED
        if self.matcher == "exact":  # COLMAP then only verifies the pairs: their matches exist
            self._write_exact_matches(todo, verification.min_num_inliers)
        with colmap.quiet_native_stderr():
            pc.match_image_pairs(
                self.db,
                matching_options=matching,
                pairing_options=pairing,
                verification_options=verification,
                device=pc.Device.cpu,
            )
        self._matched |= set(todo)

    def _write_exact_matches(self, pairs: list[tuple[int, int]], min_matches: int) -> None:
        """Each pair's exact matches (descriptor_matching.py) written to the database as COLMAP's brute-force matcher
        would: in the pair's order, none where fewer than min_matches."""
        db = self.pycolmap.Database.open(self.db)
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            desc = {i: np.asarray(db.read_descriptors(ids[self.name(i)]).data) for i in {i for p in pairs for i in p}}
            for a, b in pairs:
                m = match_descriptors(desc[a], desc[b])
                db.write_matches(ids[self.name(a)], ids[self.name(b)], m if len(m) >= min_matches else m[:0])
        finally:
            db.close()

    def undistorted(self, frames: Iterable[int], f_px: float, pp: tuple[float, float], k1: float) -> FrameStore:
        """A store of the given frames whose keypoints are this store's, undistorted to the pinhole of focal f_px and
        principal point pp (pixel centres at integers, lens.py's SIMPLE_RADIAL), those that land outside the frame
        dropped with their descriptors; no matches yet (each pair is matched and verified again there, on the
        undistorted keypoints). Its features are never extracted again (they are this store's: extracted here first);
        this store must stay open while it is used (its images). Measured against extracting the undistorted frames
        anew (docs/method.md 2d)."""
        frames = sorted(set(frames))
        self.extract(frames)
        child = object.__new__(FrameStore)  # not __init__: no images to write, no features to extract
        child._state(self.pycolmap, self.size, self.threads, frames, self.matcher)
        child.images, child.reader, child._extracted = self.images, self.reader, set(frames)
        with self._db_lock:
            shutil.copyfile(self.db, child.db)
        db = self.pycolmap.Database.open(child.db)
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            features = {
                i: (db.read_keypoints(ids[self.name(i)]), db.read_descriptors(ids[self.name(i)])) for i in frames
            }
            for clear in (db.clear_two_view_geometries, db.clear_matches, db.clear_keypoints, db.clear_descriptors):
                clear()
            for i, (kp, desc) in features.items():
                kept = undistort_keypoints(kp, self.size, f_px, pp, k1)
                db.write_keypoints(ids[self.name(i)], kept[0])
                db.write_descriptors(ids[self.name(i)], self.pycolmap.FeatureDescriptors(desc.type, desc.data[kept[1]]))
        finally:
            db.close()
        return child

    def copy_database(self, kind: str = "map") -> Path:
        """A copy of the database for one mapping, named kind<n>.db (each start sets its own camera in its copy; safe
        from threads)."""
        with self._lock:
            self._copies += 1
            dest = self.work / f"{kind}{self._copies}.db"
        shutil.copyfile(self.db, dest)
        return dest

    def close(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)

    def __enter__(self) -> FrameStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
