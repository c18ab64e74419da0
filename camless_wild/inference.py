"""Checkpoint -> model -> predictions: load a run or checkpoint, and run it in batches (disparity, pose and K for pairs).

The one inference path under eval, predict, calibrate, export and the demo."""

from __future__ import annotations

import importlib.util
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from camless_wild import run_folder
from camless_wild.config import TrainConfig
from camless_wild.data.frames import image_to_tensor
from camless_wild.device import resolve_device
from camless_wild.errors import ConfigError, WeightsError
from camless_wild.geometry import disp_to_depth, transformation_from_parameters
from camless_wild.networks.model import CamLessModel, ModelOptions
from camless_wild.options import BACKENDS

INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")  # normalised: fx/W, fy/H, cx/W, cy/H


class DepthOutputs(torch.nn.Module):
    """image [B,3,H,W] in [0,1] -> (disparity [B,1,H,W] sigmoid output, uncertainty [B,1,H,W]; zeros without the head).
    The depth net as ONNX sees it (export and the onnxruntime backend)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(image)
        disp = out["disp"][0]
        unc = out["uncertainty"][0] if out["uncertainty"] is not None else torch.zeros_like(disp)
        return disp, unc


class LoadedModel:
    """A trained model in eval mode with the config it was trained with, where it came from and its step; `run_depth`
    runs its depth net on the chosen backend."""

    def __init__(self, model: CamLessModel, config: TrainConfig, path: Path, step: int, device: torch.device):
        self.model, self.config, self.path, self.step, self.device = model, config, path, step, device
        self.backend = "torch"
        self._channels_last = False
        self._session = None
        self._tmp = None

    @property
    def size(self) -> tuple[int, int]:
        return self.config.width, self.config.height

    def run_cameras(self):
        """The K of every video the run trained on (run_folder.load_cameras, video_cameras.RunCameras) when the model is
        a checkpoint inside its run folder (RUN/checkpoints/); None for a --camera net run or a file on its own."""
        if self.path.parent.name != run_folder.CHECKPOINTS:
            return None
        return run_folder.load_cameras(self.path.parent.parent)

    def use_backend(self, name: str) -> str:
        """torch (channels_last on the CPU), onnxruntime (CPU; needs the [export] extra) or auto; returns the one in use."""

        if name not in BACKENDS:
            raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, not '{name}'")
        have_ort = _importable("onnxruntime") and _importable("onnx")
        if name == "auto":
            name = "onnxruntime" if have_ort and self.device.type == "cpu" else "torch"
        if name == "onnxruntime":
            if not have_ort:
                raise ConfigError("--backend onnxruntime needs the export extra: pip install 'camless-wild[export]'")
            if self.device.type != "cpu":
                raise ConfigError("--backend onnxruntime runs on the CPU here; use --backend torch with --device cuda")
        if name == "torch" and self.device.type == "cpu":
            self.model.depth.to(memory_format=torch.channels_last)  # measured: 129 -> 105 ms at 640x192, same numbers
            self._channels_last = True
        self.backend = name
        return name

    @torch.no_grad()
    def run_depth(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """[B,3,H,W] (H, W multiples of 32) -> (sigmoid disparity [B,1,H,W], uncertainty [B,1,H,W] or None), on the device."""
        if self.backend == "onnxruntime":
            if self._session is None:
                self._session = self._onnx_session()
            disp, unc = self._session.run(None, {"image": x.detach().cpu().float().numpy()})
            return torch.from_numpy(disp), torch.from_numpy(unc) if self.model.options.uncertainty else None
        if self._channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        out = self.model.depth(x.to(self.device))
        return out["disp"][0], out["uncertainty"][0] if out["uncertainty"] is not None else None

    def _onnx_session(self):

        import onnxruntime  # lazy: spares importing onnxruntime

        self._tmp = tempfile.TemporaryDirectory(prefix="camless_ort_")
        path = Path(self._tmp.name) / "depth.onnx"
        w, h = self.size
        dyn = {0: "batch", 2: "height", 3: "width"}
        net = DepthOutputs(self.model.depth).eval()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                net,
                (torch.rand(1, 3, h, w),),
                str(path),
                dynamo=False,
                input_names=["image"],
                output_names=["disparity", "uncertainty"],
                opset_version=17,
                dynamic_axes={"image": dyn, "disparity": dyn, "uncertainty": dyn},
            )
        self.model.eval()  # the exporter restores the training flag of the wrapper on every child
        return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _importable(name: str) -> bool:

    return importlib.util.find_spec(name) is not None


def load_model(run_or_checkpoint: Path, device: str | None = None, backend: str = "auto") -> LoadedModel:
    """A run folder (its latest checkpoint) or a checkpoint file -> the model in eval mode, its depth net on `backend`
    (auto: the fastest correct one here, see `LoadedModel.use_backend`); clear errors otherwise."""

    dev = resolve_device(device)  # before any work
    path = run_folder.find_checkpoint(Path(run_or_checkpoint))
    ck = run_folder.load_checkpoint(path)
    try:
        opts_d = dict(ck["model_options"])
        known = {f.name for f in fields(ModelOptions)}
        opts = ModelOptions(**{k: v for k, v in opts_d.items() if k in known})
        opts.pretrained = "none"  # the weights come from the checkpoint
        cfg = TrainConfig.from_dict(ck.get("config", {}), f"checkpoint {path}")
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(
            f"checkpoint {path} has no usable model description ({e}); it was not written by camless train"
        ) from None
    model = CamLessModel(opts)
    missing, unexpected = [], []
    try:
        res = model.load_state_dict(ck["model"], strict=False)
        missing, unexpected = list(res.missing_keys), list(res.unexpected_keys)
    except RuntimeError as e:
        n = str(e).count("size mismatch")
        raise WeightsError(
            f"checkpoint {path} does not fit a {opts.encoder}/{opts.pose_encoder} model ({n} weights of other shapes); "
            f"it was written for another architecture, or the file was edited"
        ) from None
    if missing or unexpected:
        raise WeightsError(
            f"checkpoint {path} does not fit a {opts.encoder}/{opts.pose_encoder} model: {len(missing)} weights missing, "
            f"{len(unexpected)} unexpected (e.g. {(missing or unexpected)[0]})"
        )
    model.to(dev).eval()
    loaded = LoadedModel(model, cfg, path, int(ck.get("step", 0)), dev)
    loaded.use_backend(backend)
    return loaded


def scaled_disparity(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """The decoder's sigmoid disparity [B, 1, H, W] -> 1 / depth for the model's depth range (what the protocols and
    predict resize to the ground truth / input size)."""
    return 1.0 / disp_to_depth(disp, min_depth, max_depth)


def post_process_disparity(disp: np.ndarray) -> np.ndarray:
    """monodepth2's flip post-processing: [B, H, W] of stacked (disp, flipped disp) halves -> blended [B/2, H, W]."""
    n = disp.shape[0] // 2
    left, right = disp[:n], disp[n:, :, ::-1]
    _, h, w = left.shape
    m = 0.5 * (left + right)
    lx, _ = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    l_mask = (1.0 - np.clip(20 * (lx - 0.05), 0, 1))[None]
    r_mask = l_mask[:, :, ::-1]
    return r_mask * left + l_mask * right + (1.0 - l_mask - r_mask) * m


@torch.no_grad()
def predict_disparity(
    loaded: LoadedModel,
    images: Iterable[np.ndarray],
    batch_size: int = 8,
    post_process: bool = False,
    with_uncertainty: bool = False,
) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """RGB uint8 images (any size) -> (scaled disparity at the train size, uncertainty or None), in order.

    Scaled disparity = 1 / depth for the model's depth range (what the protocol resizes to the ground truth).
    """
    w, h = loaded.size
    opts = loaded.model.options
    buf: list[torch.Tensor] = []

    def flush() -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
        x = torch.stack(buf).to(loaded.device)
        if post_process:
            x = torch.cat([x, x.flip(-1)])
        d, u = loaded.run_depth(x)
        disp = scaled_disparity(d, opts.min_depth, opts.max_depth)[:, 0].float().cpu().numpy()
        unc = u[:, 0].float().cpu().numpy() if (with_uncertainty and u is not None) else None
        if post_process:
            disp = post_process_disparity(disp)
            if unc is not None:
                unc = unc[: len(disp)]
        for i in range(len(disp)):
            yield disp[i], None if unc is None else unc[i]
        buf.clear()

    for img in images:
        buf.append(image_to_tensor(img, (w, h)))
        if len(buf) == batch_size:
            yield from flush()
    if buf:
        yield from flush()


@torch.no_grad()
def predict_pairs(
    loaded: LoadedModel, frames: Iterable[np.ndarray], batch_size: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive RGB frames -> (T_{i -> i+1} [N-1, 4, 4], normalised K per pair [N-1, 4]) from the pose and camera nets.

    Frames of another size are resized directly; a square-pixel camera model then gets the stretch as pixel aspect.
    """

    w, h = loaded.size
    Ts, Ks = [], []
    prev = None
    pairs: list[torch.Tensor] = []
    aspects: list[float] = []

    def flush():
        x = torch.stack(pairs).to(loaded.device)
        aa, tr, kn = loaded.model.pose_camera(x, torch.tensor(aspects, device=loaded.device))
        Ts.append(transformation_from_parameters(aa, tr).double().cpu().numpy())
        Ks.append(kn.double().cpu().numpy())
        pairs.clear()
        aspects.clear()

    for img in frames:
        t = image_to_tensor(img, (w, h))
        if prev is not None:
            pairs.append(torch.cat([prev, t], 0))
            aspects.append((h / img.shape[0]) / (w / img.shape[1]))
            if len(pairs) == batch_size:
                flush()
        prev = t
    if pairs:
        flush()
    if not Ts:
        return np.zeros((0, 4, 4)), np.zeros((0, 4))
    return np.concatenate(Ts), np.concatenate(Ks)


def intrinsics_summary(k_pairs: np.ndarray, reference: tuple[float, float, float, float] | None) -> dict:
    """Mean and std of (fx/W, fy/H, cx/W, cy/H) over pairs; absolute and % error against a reference when given."""
    out = {}
    for j, name in enumerate(INTRINSIC_KEYS):
        d = {"mean": float(k_pairs[:, j].mean()), "std": float(k_pairs[:, j].std())}
        if reference is not None:
            d["reference"] = float(reference[j])
            d["abs_error"] = abs(d["mean"] - reference[j])
            d["pct_error"] = 100.0 * d["abs_error"] / abs(reference[j])
        out[name] = d
    out["n_pairs"] = int(len(k_pairs))
    return out


def describe(loaded: LoadedModel) -> dict:
    return {
        "checkpoint": str(loaded.path),
        "step": loaded.step,
        "depth_backend": loaded.backend,
        "config": asdict(loaded.config),
    }
