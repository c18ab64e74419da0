"""The closed sets of choices as Enums, so that --help lists them and shell completion offers them (from the library's
own constants: one place per option)."""

from __future__ import annotations

from enum import Enum

from camless_wild.options import (
    BACKENDS,
    CAMERA_MODELS,
    CAMERA_MODES,
    ENCODERS,
    EXECUTORS,
    EXPORT_FORMATS,
    EXPORT_PARTS,
    GROUND_TRUTHS,
    KERNELS,
    KITTI_RESIZES,
    LEARNED_OR_GIVEN,
    LENSES,
    ON_OFF,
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
Lens = _choices("Lens", LENSES)
PoseReading = _choices("PoseReading", POSE_READINGS)
ExportFormat = _choices("ExportFormat", EXPORT_FORMATS)
ExportWhat = _choices("ExportWhat", EXPORT_PARTS)
Executor = _choices("Executor", EXECUTORS)
Resize = _choices("Resize", KITTI_RESIZES)
GroundTruth = _choices("GroundTruth", GROUND_TRUTHS)
Backend = _choices("Backend", BACKENDS)
Kernels = _choices("Kernels", KERNELS)
OnOff = _choices("OnOff", ON_OFF)


def value(v):
    """An Enum choice -> its string (None and plain values pass through)."""
    return v.value if isinstance(v, Enum) else v
