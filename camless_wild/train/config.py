"""The training configuration: every METHOD.md knob, saved as RUN/config.json; defaults are the paper's."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from camless_wild.errors import ConfigError
from camless_wild.networks.model import ModelOptions


@dataclass
class TrainConfig:
    # data
    data: list[str] = field(default_factory=lambda: ["data"])
    mix: str = "kitti,wild"
    val_data: list[str] = field(default_factory=list)  # name=PATH or DIR; validation each epoch when it has ground truth
    width: int = 640
    height: int = 192
    workers: int = field(default_factory=lambda: min(4, os.cpu_count() or 1))
    augment: bool = True
    # model
    encoder: str = "resnext50_32x4d"
    pose_encoder: str = "resnet50"
    pretrained: str = "imagenet"
    upsample: str = "espcn"
    uncertainty: bool = True
    intrinsics: str = "learned"  # learned | given
    camera: str = "square"  # square: one focal length in pixels (METHOD.md 2b) | free: fx, fy separate (the paper)
    principal_point: str = "centre"  # centre: fixed at the image centre | learned (the paper)
    pose_reading: str = "plain"  # plain (the paper) | focal: pitch, yaw, t_x, t_y read in units of the focal length
    pose: str = "learned"  # learned | given (from shards with poses, e.g. synthetic)
    depth: str = "learned"  # learned | given (from shards with depth, e.g. synthetic): a debugging switch
    per_pair_intrinsics: bool = False
    init_depth: float | None = None  # initial depth (m) of the depth net; None: 0.2 m (sigmoid 0), or 10 m with --pose given
    # loss
    smoothness_weight: float = 1e-3
    second_order: bool = True
    automask: bool = True
    scales: int = 4
    # optimisation
    batch_size: int = 12
    epochs: int = 25
    steps: int | None = None  # bound by optimizer steps instead (smoke runs, tests)
    lr: float = 1e-4
    camera_lr: float | None = None  # lr of the camera heads' biases (the K they start from); None: lr (the paper)
    camera_warmup: int = 0  # steps during which K stays at its init (no gradient to the camera net); 0: the paper
    lr_step_epochs: int = 15  # lr *= lr_gamma at the END of this many epochs
    lr_gamma: float = 0.1
    epoch_length: int | None = None  # samples per epoch; default: the size of the mixed datasets
    seed: int = 0
    amp: bool = False
    deterministic: bool = False
    max_nonfinite: int = 20  # consecutive non-finite losses before the run stops
    # logging and checkpoints
    log_every: int = 10
    image_every: int = 250
    save_every: int = 1000  # steps; plus one checkpoint at every epoch end
    keep_checkpoints: int = 3

    def model_options(self) -> ModelOptions:
        return ModelOptions(encoder=self.encoder, pose_encoder=self.pose_encoder, pretrained=self.pretrained,
                            upsample=self.upsample, uncertainty=self.uncertainty, intrinsics=self.intrinsics, camera=self.camera,
                            principal_point=self.principal_point, pose_reading=self.pose_reading, pose=self.pose, depth=self.depth,
                            per_pair_intrinsics=self.per_pair_intrinsics,
                            init_depth=self.init_depth if self.init_depth is not None else (10.0 if self.pose == "given" else None))

    def validate(self) -> None:
        if self.width % 32 or self.height % 32 or self.width <= 0 or self.height <= 0:
            raise ConfigError(f"size {self.width}x{self.height}: width and height must be positive multiples of 32")
        if self.batch_size < 1:
            raise ConfigError("batch size must be >= 1")
        if self.steps is not None and self.steps < 1:
            raise ConfigError("--steps must be >= 1")
        if self.epochs < 1:
            raise ConfigError("--epochs must be >= 1")
        if self.lr <= 0 or (self.camera_lr is not None and self.camera_lr <= 0):
            raise ConfigError("--lr and --camera-lr must be positive")
        if self.camera_warmup < 0:
            raise ConfigError("--camera-warmup must be >= 0 steps")
        if self.scales != 4:
            raise ConfigError("the decoder has 4 output scales; scales must be 4")
        self.model_options().validate()

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown configuration keys: {', '.join(unknown)}; see a run's config.json for the valid ones")
        return cls(**d)

    @classmethod
    def load(cls, path: Path) -> "TrainConfig":
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            d = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file {p} is not valid JSON ({e}); fix it or start from a run's config.json") from None
        if not isinstance(d, dict):
            raise ConfigError(f"config file {p} must hold a JSON object")
        try:
            return cls.from_dict(d)
        except TypeError as e:
            raise ConfigError(f"config file {p}: {e}") from None
