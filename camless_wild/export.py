"""Portable models: the depth net (disparity, uncertainty) and the pose+camera net, as ONNX or TorchScript."""

from __future__ import annotations

import warnings
from dataclasses import asdict
from pathlib import Path

import torch

from camless_wild import run_folder
from camless_wild.errors import ConfigError
from camless_wild.inference import DepthOutputs, LoadedModel
from camless_wild.io import atomic_output
from camless_wild.options import EXPORT_FORMATS, EXPORT_PARTS

DepthExport = DepthOutputs  # the depth net as exported (image -> disparity, uncertainty)


class PoseExport(torch.nn.Module):
    """pair [B,6,H,W] (earlier frame first) -> (axis-angle [B,3], translation [B,3], normalised K [B,4] = fx/W fy/H cx/W cy/H)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.net(pair)


def modules(loaded: LoadedModel, what: str) -> dict[str, tuple[torch.nn.Module, torch.Tensor, list[str], list[str]]]:
    w, h = loaded.size
    out = {}
    if what in ("depth", "all"):
        out["depth"] = (
            DepthExport(loaded.model.depth).eval(),
            torch.rand(1, 3, h, w),
            ["image"],
            ["disparity", "uncertainty"],
        )
    if what in ("pose", "all"):
        out["pose"] = (
            PoseExport(loaded.model.pose_camera).eval(),
            torch.rand(1, 6, h, w),
            ["pair"],
            ["axisangle", "translation", "intrinsics"],
        )
    return out


def export_weights(loaded: LoadedModel, out: Path) -> Path:
    """The model's weights with its options and config, loadable with weights_only=True: a fraction of a training
    checkpoint (no optimizer state), accepted wherever a run or checkpoint is."""

    state = {k: v.detach().cpu() for k, v in loaded.model.state_dict().items()}
    payload = {
        "format": run_folder.WEIGHTS_FORMAT,
        "model": state,
        "model_options": asdict(loaded.model.options),
        "config": loaded.config.to_dict(),
        "step": loaded.step,
    }
    with atomic_output(Path(out)) as tmp, open(tmp, "wb") as f:
        torch.save(payload, f)
    return Path(out)


def check_options(fmt: str, what: str) -> None:
    if fmt not in EXPORT_FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(EXPORT_FORMATS)}, not '{fmt}'")
    if what not in EXPORT_PARTS:
        raise ConfigError(f"--what must be one of {', '.join(EXPORT_PARTS)}, not '{what}'")
    if fmt == "onnx":
        try:
            import onnx  # noqa: F401  (torch's exporter writes through it)
        except ImportError:
            raise ConfigError("--format onnx needs the export extra: pip install 'camless-wild[export]'") from None


def export(loaded: LoadedModel, fmt: str, out: Path, what: str = "depth") -> list[Path]:
    """Write the requested nets; with what=all, OUT gets _depth / _pose before its suffix."""
    check_options(fmt, what)
    out = Path(out)
    if fmt == "weights":
        return [export_weights(loaded, out)]
    out.parent.mkdir(parents=True, exist_ok=True)
    loaded.model.cpu().eval()
    written = []
    for name, (mod, example, inputs, outputs) in modules(loaded, what).items():
        path = out if what != "all" else out.with_name(f"{out.stem}_{name}{out.suffix}")
        with warnings.catch_warnings(), atomic_output(path) as tmp:
            warnings.simplefilter("ignore")
            if fmt == "onnx":
                torch.onnx.export(
                    mod,
                    (example,),
                    str(tmp),
                    dynamo=False,
                    input_names=inputs,
                    output_names=outputs,
                    opset_version=17,
                    dynamic_axes={inputs[0]: {0: "batch"}, **{o: {0: "batch"} for o in outputs}},
                )
            else:
                with torch.no_grad():
                    torch.jit.save(torch.jit.trace(mod, example), str(tmp))
        mod.eval()  # the ONNX exporter restores the training flag of the wrapper on every child
        written.append(path)
    return written
