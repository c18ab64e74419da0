"""The training configuration: every docs/method.md knob, saved as RUN/config.json; defaults are the paper's.

Nested: `model` (the networks, networks/model.py ModelOptions) and `loss` (losses.py LossOptions) are the options of
their owners; the rest is data, optimisation and logging. `resolve` turns --resume / --config / flags into one config.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

from camless_wild.errors import ConfigError
from camless_wild.options import KERNELS, LossOptions, ModelOptions


def _paper_model() -> ModelOptions:
    return ModelOptions(pretrained="imagenet")


@dataclass
class TrainConfig:
    # data
    data: list[str] = field(default_factory=lambda: ["data"])
    mix: str = "kitti,wild"
    val_data: list[str] = field(default_factory=list)  # name=PATH or DIR, with ground truth: validated each val_every
    width: int = 640
    height: int = 192
    workers: int = field(default_factory=lambda: min(4, os.cpu_count() or 1))
    augment: bool = True
    # the networks and the loss, owned by their modules
    model: ModelOptions = field(default_factory=_paper_model)
    loss: LossOptions = field(default_factory=LossOptions)
    # optimisation
    batch_size: int = 12
    epochs: int = 25
    steps: int | None = None  # bound by optimizer steps instead (smoke runs, tests)
    lr: float = 1e-4
    focal: float | None = None  # --camera video: this f/W for every video instead of its self-calibration
    # --camera video: learn one scale of each video's focal length from the photometric loss (to measure; not the default)
    refine_focal: bool = False
    refine_focal_lr: float = 1e-4  # Adam moves a log-scale by ~lr a step: 500 steps move f by at most ~5 %
    refine_focal_warmup: int = 100  # steps during which every video keeps its assigned focal length
    camera_lr: float | None = None  # lr of the camera heads' biases (the K they start from); None: lr (the paper)
    camera_warmup: int = 0  # steps during which K stays at its init (no gradient to the camera net); 0: the paper
    lr_step_epochs: int = 15  # lr *= lr_gamma at the END of this many epochs
    lr_gamma: float = 0.1
    epoch_length: int | None = None  # samples per epoch; default: the size of the mixed datasets
    seed: int = 0
    amp: bool = False
    kernels: str = "fast"  # fast | reference: the plain formulas and torch's Adam loop (tested to agree)
    deterministic: bool = False
    max_nonfinite: int = 20  # consecutive non-finite losses before the run stops
    # logging and checkpoints
    log_every: int = 10
    val_every: int | None = None  # steps between validations; None: at every epoch end (the paper)
    image_every: int = 250
    save_every: int = 1000  # steps; plus one checkpoint at every epoch end
    keep_checkpoints: int = 3

    def validate(self) -> TrainConfig:
        if self.width % 32 or self.height % 32 or self.width <= 0 or self.height <= 0:
            raise ConfigError(f"size {self.width}x{self.height}: width and height must be positive multiples of 32")
        for name in ("batch_size", "epochs", "log_every", "save_every", "keep_checkpoints", "max_nonfinite"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, not {getattr(self, name)}")
        for name in ("steps", "val_every", "epoch_length"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, not {v}")
        for name in ("lr", "camera_lr", "refine_focal_lr", "lr_gamma"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):  # NaN and inf too: they would train NaN weights
                raise ConfigError(f"--{name.replace('_', '-')} must be a positive finite number, not {v}")
        if self.focal is not None and not (0 < self.focal < 100):  # NaN fails too
            raise ConfigError(f"--focal is f/W, a positive number such as 0.9; not {self.focal}")
        if self.focal is not None and self.model.camera != "video":
            raise ConfigError("--focal gives every video's focal length; it needs --camera video")
        if self.camera_warmup < 0 or self.refine_focal_warmup < 0:
            raise ConfigError("--camera-warmup and --refine-focal-warmup must be >= 0 steps")
        if self.refine_focal and self.model.camera != "video":
            raise ConfigError("--refine-focal refines each video's own focal length; it needs --camera video")
        if self.kernels not in KERNELS:
            raise ConfigError(f"--kernels must be one of {', '.join(KERNELS)}, not '{self.kernels}'")
        if self.workers < 0:
            raise ConfigError(f"--workers must be >= 0, not {self.workers}")
        if self.image_every < 0:
            raise ConfigError(f"image_every (steps between TensorBoard images) must be >= 0, not {self.image_every}")
        self.model.validate()
        return self

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, d: dict, where: str = "configuration") -> TrainConfig:
        """A config from its JSON form (also the flat form of runs before the nested config); ConfigError naming the
        key when a key is unknown or a value has the wrong type."""
        d = dict(d)
        for part in ("model", "loss"):
            if part in d and not isinstance(d[part], dict):
                raise ConfigError(f"{where}: '{part}' must be an object of options ({{...}}), not {d[part]!r}")
        model = dict(d.pop("model", {}))
        loss = dict(d.pop("loss", {}))
        names = {f.name for f in fields(cls)}
        model_names = {f.name for f in fields(ModelOptions)}
        loss_names = {f.name for f in fields(LossOptions)}
        for k in list(d):  # the flat form: model and loss keys at the top level
            if k not in names and (k in model_names or k == "intrinsics"):
                model[k] = d.pop(k)
            elif k not in names and k in loss_names:
                loss[k] = d.pop(k)
        d.pop("scales", None)  # a fixed 4 in every config written before it went
        d.pop("cameras", None)  # what the run found (video_cameras.py sums it up, the trainer writes it), not an option
        if "intrinsics" in model:  # before --camera video: intrinsics learned | given, camera square | free
            model["camera_model"] = model.pop("camera", "square")
            model["camera"] = {"learned": "net", "given": "given"}.get(model.pop("intrinsics"), "net")
        if "uncertainty" in loss:
            loss.pop("uncertainty")  # it follows the model (the loss weights by the head's output)
        unknown = (
            sorted(set(d) - names)
            + sorted(f"model.{k}" for k in set(model) - model_names)
            + sorted(f"loss.{k}" for k in set(loss) - loss_names)
        )
        if unknown:
            raise ConfigError(
                f"{where}: unknown configuration keys: {', '.join(unknown)}; see a run's config.json for the valid ones"
            )
        base = cls()
        m = _typed(ModelOptions, _paper_model(), model, where, "model.")
        lo = _typed(LossOptions, LossOptions(), loss, where, "loss.")
        top = _typed(cls, base, d, where, "")
        return replace(top, model=m, loss=lo)

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            d = json.loads(p.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise ConfigError(
                f"config file {p} is not valid JSON ({e}); fix it or start from a run's config.json"
            ) from None
        if not isinstance(d, dict):
            raise ConfigError(f"config file {p} must hold a JSON object")
        cfg = cls.from_dict(d, f"config file {p}")
        # a relative data path (a config written before they were stored absolute, or by hand) is the config's folder's
        # where it exists there, else the working directory's, as it always was
        cfg.data = [anchored(x, p.parent, only_existing=True) for x in cfg.data]
        cfg.val_data = [anchored(x, p.parent, only_existing=True) for x in cfg.val_data]
        return cfg

    def with_absolute_data(self, base: Path | None = None) -> TrainConfig:
        """The config with every --data / --val path absolute (relative ones taken from base, default the working
        directory): what RUN/config.json stores, so that a run can be resumed, reused as --config and evaluated from
        any folder."""
        base = Path.cwd() if base is None else Path(base)
        return replace(
            self, data=[anchored(x, base) for x in self.data], val_data=[anchored(x, base) for x in self.val_data]
        )


def anchored(item: str, base: Path, only_existing: bool = False) -> str:
    """A --data / --val item (DIR or name=PATH) with a relative PATH made absolute against base (only where it exists
    there, with only_existing); absolute paths as they are."""
    name, sep, path = item.partition("=") if "=" in item else ("", "", item)
    if not path or Path(path).is_absolute():
        return item
    full = Path(os.path.abspath(Path(base) / path))
    if only_existing and not full.exists():
        return item
    return f"{name}{sep}{full}"


def _allowed(annotation: str) -> tuple[type, ...]:
    """'int | None' -> (int, NoneType); 'list[str]' -> (list,); floats accept ints."""
    out: list[type] = []
    for part in annotation.split("|"):
        part = part.strip()
        base = part.split("[", 1)[0]
        t = {"int": int, "float": float, "str": str, "bool": bool, "list": list, "dict": dict, "None": type(None)}.get(
            base
        )
        if t is None:
            return (object,)
        out.append(t)
        if t is float:
            out.append(int)
    return tuple(out)


def _typed(cls, default, values: dict, where: str, prefix: str):
    """default with values applied, each type-checked against the dataclass annotation."""
    hints = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "object") for f in fields(cls)}
    for k, v in values.items():
        allowed = _allowed(hints[k])
        ok = isinstance(v, allowed) and not (isinstance(v, bool) and bool not in allowed)
        if isinstance(v, list) and "list[str]" in hints[k]:
            ok = ok and all(isinstance(x, str) for x in v)
        if not ok:
            want = hints[k].replace(" | None", " or null")
            raise ConfigError(f"{where}: {prefix}{k} must be {want}, not {json.dumps(v)}")
        if isinstance(v, int) and not isinstance(v, bool) and hints[k].split("|")[0].strip() == "float":
            values[k] = float(v)  # JSON writes 1.0 as 1
    return replace(default, **values)


# --- from the command line -------------------------------------------------------------------------------------------
NOT_CONFIG = ("out", "resume", "config", "device")  # train's flags that are not configuration


def set_option(cfg: TrainConfig, name: str, value: Any) -> None:
    """Set the option a flag names: a TrainConfig field, a model or loss field (by its own name), or `size` (WxH)."""
    from camless_wild.data.frames import parse_size  # lazy: spares importing cv2

    value = value.value if isinstance(value, Enum) else value  # a CLI choice
    if name == "size":
        cfg.width, cfg.height = parse_size(value)
        return
    value = list(value) if isinstance(value, (list, tuple)) else value
    for target in (cfg, cfg.model, cfg.loss):
        if name in {f.name for f in fields(target)} and not is_dataclass(getattr(target, name)):
            setattr(target, name, value)
            return
    raise ConfigError(f"no configuration option is called '{name}'")


def resolve(run_config: TrainConfig | None, config: Path | None, flags: dict[str, Any]) -> TrainConfig:
    """The config a `camless train` call means: the run's own (run_config, read by run_folder.resolve_config when
    resuming) unless --config is given, else --config, else the defaults; then every flag that was given (not None, not
    empty) on top."""
    if run_config is not None and config is None:
        cfg = run_config
    elif config is not None:
        cfg = TrainConfig.load(config)
    else:
        cfg = TrainConfig()
    for name, value in flags.items():
        if name in NOT_CONFIG or value is None or (isinstance(value, (list, tuple)) and not value):
            continue
        set_option(cfg, name, value)
    return cfg


def configure(**options: Any) -> TrainConfig:
    """The defaults with options set by name, as flags would (`configure(encoder="resnet18", camera="net", steps=10)`)."""
    cfg = TrainConfig()
    for name, value in options.items():
        set_option(cfg, name, value)
    return cfg


def default_of(name: str) -> Any:
    """The default of an option named as its flag (a TrainConfig, model or loss field, or `size`)."""
    cfg = TrainConfig()
    if name == "size":
        return f"{cfg.width}x{cfg.height}"
    for target in (cfg, cfg.model, cfg.loss):
        if name in {f.name for f in fields(target)}:
            return getattr(target, name)
    raise ConfigError(f"no configuration option is called '{name}'")
