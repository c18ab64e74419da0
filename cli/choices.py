"""The closed sets of choices as Enums, so that --help lists them and shell completion offers them (from the library's
own constants: one place per option)."""

from __future__ import annotations

from enum import Enum

from camless_wild.options import (
    BACKENDS,
    CAMERA_MODELS,
    CAMERA_MODES,
    ENCODERS,
    KERNELS,
    LEARNED_OR_GIVEN,
    POSE_READINGS,
    PRINCIPAL_POINTS,
    UPSAMPLES,
)


def _choices(name: str, values) -> type[Enum]:
    return Enum(name, [(v, v) for v in values], type=str)


Encoder = _choices("Encoder", ENCODERS)
Upsample = _choices("Upsample", UPSAMPLES)
LearnedOrGiven = _choices("LearnedOrGiven", LEARNED_OR_GIVEN)  # --pose, --depth
CameraMode = _choices("CameraMode", CAMERA_MODES)
CameraModel = _choices("CameraModel", CAMERA_MODELS)
PrincipalPoint = _choices("PrincipalPoint", PRINCIPAL_POINTS)
PoseReading = _choices("PoseReading", POSE_READINGS)
ExportFormat = _choices("ExportFormat", ("onnx", "torchscript", "weights"))
ExportWhat = _choices("ExportWhat", ("depth", "pose", "all"))
Executor = _choices("Executor", ("local", "dask"))
Resize = _choices("Resize", ("crop", "direct"))
GroundTruth = _choices("GroundTruth", ("auto", "velodyne", "annotated"))
Backend = _choices("Backend", BACKENDS)
Kernels = _choices("Kernels", KERNELS)
OnOff = _choices("OnOff", ("on", "off"))


def value(v):
    """An Enum choice -> its string (None and plain values pass through)."""
    return v.value if isinstance(v, Enum) else v
