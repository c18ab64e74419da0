"""Training data: triplets (t-1, t, t+1) inside shard segments, datasets by name, and the mixing sampler."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from camless_wild.camera.lens import undistort_image, undistortion_maps
from camless_wild.camera.video_cameras import VideoInput
from camless_wild.data import augment
from camless_wild.data.frames import image_to_tensor
from camless_wild.data.shards import ShardReader
from camless_wild.errors import DataError
from camless_wild.geometry import adjust_intrinsics

OFFSETS = (-1, 0, 1)


class ShardTriplets:
    """The triplet centres of one shard; the file is opened lazily (once per DataLoader worker) by its ShardReader."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.reader = ShardReader(self.path)
        if not self.reader.valid():
            raise DataError(f"shard {self.path} is corrupt or incomplete; delete it and rerun ingest / kitti prepare")
        r = self.reader
        seg = r.array("segment")
        self.has_depth = r.has("depth")
        self.has_pose = r.has("pose")
        target = r.array("is_target").astype(bool) if r.has("is_target") else np.ones(len(seg), bool)
        self.size = r.size
        self.kind = r.kind
        k = r.intrinsics
        self.metadata_K = None if k is None else tuple(float(x) for x in k)  # KITTI's calibration, the synthetic truth
        self.metadata_k1 = r.distortion[0]  # the synthetic lens's truth (0 for KITTI)
        self.video_camera = r.video_camera  # the self-calibration (None: made before it, or --calibrate off)
        self.static = r.static_mask  # what never moves in the video (static_mask.py), kept out of the loss
        self.source = str(r.attrs.get("source", ""))
        # the K a sample carries (normalised to the stored frames): the metadata's until the trainer assigns the run's
        self.K_norm = None if k is None else np.asarray(k, dtype=np.float32)
        self.video_index: int | None = None  # the video's place in the run's cameras (set by the trainer)
        self.k1 = 0.0  # the video's lens (set by the trainer): its frames are undistorted to the pinhole of K_norm
        self._maps = None
        r.close()  # reopened in the process that loads
        n = len(seg)
        ok = np.zeros(n, bool)
        if n >= 3:
            ok[1:-1] = (seg[:-2] == seg[1:-1]) & (seg[2:] == seg[1:-1])
        self.centres = np.nonzero(ok & target)[0]

    def __len__(self) -> int:
        return len(self.centres)

    def _undistorted(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """A stored frame through the video's lens -> the pinhole frame of K_norm (one remap; the maps are made once per
        process). Undistorting the frames once costs one remap a frame and keeps the warp a pinhole's; a
        distortion-aware warp would invert the lens at every pixel of every scale and step."""
        if not self.k1:
            return img
        if self._maps is None:
            h, w = img.shape[:2]
            fx, _, cx, cy = (float(v) for v in self.K_norm)
            self._maps = undistortion_maps((w, h), fx * w, cx * w, cy * h, self.k1)

        return undistort_image(img, self._maps, interpolation)

    def load(self, i: int, width: int, height: int) -> dict:
        r = self.reader
        c = int(self.centres[i])
        color = {}
        aspect = 1.0
        for k in OFFSETS:
            img = self._undistorted(r.frame(c + k))
            h0, w0 = img.shape[:2]
            aspect = (height / img.shape[0]) / (
                width / img.shape[1]
            )  # the stretch of the direct resize (1: aspect kept)
            color[k] = image_to_tensor(img, (width, height))
        out = {"color": color, "pixel_aspect": torch.tensor(aspect, dtype=torch.float32)}
        if self.static is not None:  # 0 where the video never moves: out of the photometric loss
            still = self._undistorted(self.static.astype(np.uint8), cv2.INTER_NEAREST)
            if still.shape != (height, width):
                still = cv2.resize(still, (width, height), interpolation=cv2.INTER_NEAREST)
            out["valid"] = torch.from_numpy(1.0 - still.astype(np.float32))[None]
        if self.K_norm is not None:
            k = self.K_norm
            if (w0, h0) != (width, height):  # the direct resize moves the principal point by half a pixel of each size
                k = np.asarray(
                    adjust_intrinsics(tuple(k), (w0, h0), (width / w0, height / h0), (0, 0, width, height)), np.float32
                )
            out["K_norm"] = torch.from_numpy(np.array(k, dtype=np.float32))
        if self.video_index is not None:
            out["video"] = torch.tensor(self.video_index, dtype=torch.long)
        if self.has_pose:
            pt = r.row("pose", c)
            out["T"] = {k: torch.from_numpy(np.linalg.inv(r.row("pose", c + k)) @ pt).float() for k in (-1, 1)}
        if self.has_depth:
            d = r.row("depth", c).astype(np.float32)
            if d.shape != (height, width):
                d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
            out["depth"] = torch.from_numpy(d)[None]
        return out


@dataclass
class NamedDataset:
    name: str
    root: Path
    shards: list[ShardTriplets]

    def __post_init__(self):
        self.offsets = np.cumsum([0] + [len(s) for s in self.shards])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, i: int) -> tuple[ShardTriplets, int]:
        j = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.shards[j], i - int(self.offsets[j])

    def camera_inputs(self) -> list:
        """What each shard says about its video's camera (video_cameras.assign's input)."""

        return [
            VideoInput(self.name, s.path.stem, s.size, s.video_camera, s.metadata_K, s.source, s.metadata_k1)
            for s in self.shards
        ]

    def use_cameras(self, cameras) -> None:
        """Each sample carries the K the run assigned to its video (video_cameras.RunCameras)."""
        for s in self.shards:
            s.K_norm = np.asarray(cameras.K_of(self.name, s.path.stem), dtype=np.float32)
            s.video_index = cameras.index_of(self.name, s.path.stem)
            s.k1 = float(cameras.videos[s.video_index].k1)
            s._maps = None

    @property
    def has_calibration(self) -> bool:
        """Every shard carries the data's own K (KITTI's calibration, the synthetic truth): what --camera given needs."""
        return all(s.metadata_K is not None for s in self.shards)

    @property
    def has_intrinsics(self) -> bool:
        return all(s.K_norm is not None for s in self.shards)

    @property
    def has_pose(self) -> bool:
        return all(s.has_pose for s in self.shards)

    @property
    def has_depth(self) -> bool:
        return all(s.has_depth for s in self.shards)


def open_dataset(name: str, root: Path) -> NamedDataset:
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"dataset '{name}': folder {root} does not exist; ingest or prepare it first")
    files = sorted((root / "shards").glob("*.h5")) or sorted(root.glob("*.h5"))
    if not files:
        raise DataError(f"dataset '{name}' at {root} has no shards (*.h5); run camless ingest / kitti prepare into it")
    shards = [ShardTriplets(p) for p in files]
    ds = NamedDataset(name, root, [s for s in shards if len(s)])
    if len(ds) == 0:
        raise DataError(f"dataset '{name}' at {root}: no shard has a triplet of consecutive frames")
    return ds


def resolve_data(data: list[str], option: str = "--data") -> dict[str, Path]:
    """--data DIR (one sub-folder per dataset name) and/or --data name=PATH -> {name: path}; `option` names the flag in
    the messages (--data, --val)."""
    out: dict[str, Path] = {}
    for item in data:
        if "=" in item:
            name, path = item.split("=", 1)
            out[name.strip()] = Path(path)
            continue
        root = Path(item)
        if not root.is_dir():
            what = "is a file, not a folder" if root.exists() else "does not exist"
            raise DataError(
                f"{option} {root} {what}; pass the folder that holds one sub-folder per dataset (e.g. data/wild)"
            )
        if (root / "shards").is_dir() or list(root.glob("*.h5")):
            out[root.name] = root
            continue
        for sub in sorted(root.iterdir()):
            if sub.is_dir() and ((sub / "shards").is_dir() or list(sub.glob("*.h5"))):
                out[sub.name] = sub
    if not out:
        raise DataError(
            f"no datasets found in {option} {' '.join(data)}; each dataset is a folder with shards/ (from camless ingest)"
        )
    return out


def parse_mix(spec: str, available: list[str]) -> dict[str, float | None]:
    """'kitti,wild' -> proportional to sizes ({name: None}); 'kitti:0.7,wild:0.3' -> probabilities."""
    items = [s.strip() for s in spec.split(",") if s.strip()]
    if not items:
        raise DataError("--mix is empty; name the datasets to train on, e.g. --mix kitti,wild")
    out: dict[str, float | None] = {}
    for it in items:
        name, _, w = it.partition(":")
        if name not in available:
            raise DataError(
                f"--mix names '{name}', which is not among the datasets found: {', '.join(available) or 'none'}"
            )
        if w:
            try:
                out[name] = float(w)
            except ValueError:
                raise DataError(f"--mix weight '{w}' for {name} is not a number") from None
            if out[name] < 0:
                raise DataError(f"--mix weight for {name} must be >= 0")
        else:
            out[name] = None
    kinds = {v is None for v in out.values()}
    if len(kinds) > 1:
        raise DataError("--mix: give weights for all datasets (kitti:0.7,wild:0.3) or for none (kitti,wild)")
    if None not in out.values():
        total = sum(out.values())
        if total <= 0:
            raise DataError("--mix weights sum to 0")
        out = {k: v / total for k, v in out.items()}
    return out


# what `--X given` reads from the data, and what to tell a user whose data lacks it
GIVEN_NEEDS = {
    "camera": (
        "has_calibration",
        "calibration (video from the internet never does); use --camera video (each video's self-calibration) or "
        "--camera net",
    ),
    "pose": ("has_pose", "poses; only synthetic shards do"),
    "depth": ("has_depth", "depth; only synthetic shards do"),
}


def check_given(datasets: list[NamedDataset], options) -> None:
    """DataError naming the datasets that lack what a `given` model option (camera, pose, depth) reads."""
    for what, (attr, hint) in GIVEN_NEEDS.items():
        if getattr(options, what) == "given":
            lacking = [d.name for d in datasets if not getattr(d, attr)]
            if lacking:
                raise DataError(f"--{what} given, but dataset(s) {', '.join(lacking)} carry no {hint}")


class TripletDataset(Dataset):
    """Keys are (dataset id, index, augmentation seed) tuples from MixSampler."""

    def __init__(
        self,
        datasets: list[NamedDataset],
        width: int,
        height: int,
        augment_on: bool = True,
        flip_p: float = 0.5,
        jitter_p: float = 1.0,
    ):
        self.datasets = datasets
        self.width, self.height = width, height
        self.augment_on = augment_on
        self.flip_p, self.jitter_p = flip_p, jitter_p
        # a batch mixes datasets: keep only the optional keys that every mixed dataset provides
        # a batch where some video has a static part carries `valid` for every sample (ones where nothing is static)
        self.valid = any(s.static is not None for d in datasets for s in d.shards)
        self.drop = {
            k
            for k, ok in (
                ("K_norm", all(d.has_intrinsics for d in datasets)),
                ("video", all(s.video_index is not None for d in datasets for s in d.shards)),
                ("T", all(d.has_pose for d in datasets)),
                ("depth", all(d.has_depth for d in datasets)),
            )
            if not ok
        }

    def __len__(self) -> int:
        return sum(len(d) for d in self.datasets)

    def __getitem__(self, key) -> dict:
        if isinstance(key, int):  # plain indexing (evaluation): no augmentation
            d, key = 0, key
            for d, ds in enumerate(self.datasets):  # noqa: B007 (d is the dataset found, read after the loop)
                if key < len(ds):
                    break
                key -= len(ds)
            key = (d, key, -1)
        d, i, seed = key
        shard, j = self.datasets[d].locate(i)
        sample = shard.load(j, self.width, self.height)
        if self.valid and "valid" not in sample:
            sample["valid"] = torch.ones(1, self.height, self.width)
        for k in self.drop:
            sample.pop(k, None)
        if self.augment_on and seed >= 0:
            g = torch.Generator().manual_seed(int(seed))
            params = augment.draw(g, flip_p=self.flip_p, jitter_p=self.jitter_p)
        else:
            params = augment.AugmentParams.identity()
        return augment.apply(sample, params)


class MixSampler(Sampler):
    """Epoch-deterministic draws: (dataset id, index, augmentation seed); shards the epoch across DDP ranks.

    proportional mix: a permutation of every sample of every mixed dataset; weighted mix: each draw picks a dataset with
    its probability and a sample uniformly. `start` skips draws already consumed (exact resume).
    """

    def __init__(
        self,
        sizes: list[int],
        weights: list[float] | None,
        seed: int,
        epoch_length: int | None = None,
        rank: int = 0,
        world: int = 1,
    ):
        self.sizes, self.weights = sizes, weights
        self.seed, self.rank, self.world = seed, rank, world
        self.epoch_length = epoch_length or sum(sizes)
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def draws(self, epoch: int) -> list[tuple[int, int, int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        n = self.epoch_length
        if self.weights is None:  # whole permutations, as many as the epoch length needs
            total = sum(self.sizes)
            flat = torch.cat([torch.randperm(total, generator=g) for _ in range(-(-n // total))])[:n].tolist()
            bounds = np.cumsum([0] + self.sizes)
            ds = np.searchsorted(bounds, flat, side="right") - 1
            pairs = [(int(d), int(i - bounds[d])) for d, i in zip(ds, flat)]
        else:
            w = torch.tensor(self.weights, dtype=torch.float64)
            ds = torch.multinomial(w, n, replacement=True, generator=g).tolist()
            u = torch.rand(n, generator=g, dtype=torch.float64).tolist()
            pairs = [(d, min(int(x * self.sizes[d]), self.sizes[d] - 1)) for d, x in zip(ds, u)]
        seeds = torch.randint(0, 2**62, (len(pairs),), generator=g).tolist()
        out = [(d, i, s) for (d, i), s in zip(pairs, seeds)]
        per_rank = len(out) // self.world
        return out[self.rank : per_rank * self.world : self.world]

    def __iter__(self) -> Iterator:
        return iter(self.draws(self.epoch)[self.start :])

    def __len__(self) -> int:
        return max(0, self.epoch_length // self.world - self.start)
