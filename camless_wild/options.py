"""The options of the networks and the loss, and the closed sets of names they accept: importable without torch, so
the CLI builds its --help, completions and argument errors without loading the networks (`camless --help` took 3.2 s
with torch imported; tests/test_cli.py checks it stays out). The modules that implement them import them from here."""

from __future__ import annotations

from dataclasses import dataclass

from camless_wild.errors import ConfigError, WeightsError

ENCODERS = ("resnet18", "resnet34", "resnet50", "resnet101", "resnext50_32x4d", "resnext101_32x8d")
CAMERA_MODES = ("video", "net", "given")  # where K comes from: docs/method.md 2c
CAMERA_MODELS = ("square", "free")
PRINCIPAL_POINTS = ("centre", "learned")
LENSES = ("video", "pinhole")
POSE_READINGS = ("plain", "focal")
UPSAMPLES = ("espcn", "nearest")  # the decoder's: sub-pixel convolution (the paper) | monodepth2's nearest
LEARNED_OR_GIVEN = ("learned", "given")  # --pose, --depth
BACKENDS = (
    "auto",
    "torch",
    "onnxruntime",
)  # auto: onnxruntime on the CPU when installed (measured fastest), else torch

MIN_DEPTH = 0.1  # metres: the disparity's range (monodepth2)
MAX_DEPTH = 100.0
KERNELS = ("fast", "reference")  # --kernels: the optimised paths, or the plain formulas they are tested against
# the other commands' closed sets (their modules import them from here, and the CLI lists them)
EXPORT_FORMATS = ("onnx", "torchscript", "weights")  # weights: the whole model for camless itself (predict, eval, ...)
EXPORT_PARTS = ("depth", "pose", "all")
EXECUTORS = ("local", "dask")  # ingest's: a local process pool, or a Dask cluster
KITTI_RESIZES = ("crop", "direct")  # width kept and a centre crop of the height (in the wild) | a stretch (monodepth2)
GROUND_TRUTHS = ("auto", "velodyne", "annotated")  # auto: annotated for eigen_benchmark, velodyne otherwise
ON_OFF = ("on", "off")
SSIM_C1 = 0.01**2  # SSIM's stabilisers for images in [0, 1] (monodepth2)
SSIM_C2 = 0.03**2
PHOTOMETRIC_ALPHA = 0.85  # the SSIM term's weight in the photometric error (monodepth2)
SIGMA_MIN = 1e-2  # uncertainty clamp: the loss is minimal at sqrt(2L), so this only bites for L < 5e-5


def check_encoder_name(name: str) -> None:
    if name not in ENCODERS:
        raise WeightsError(f"unknown encoder '{name}'; choose one of: {', '.join(ENCODERS)}")


@dataclass
class ModelOptions:
    encoder: str = "resnext50_32x4d"
    pose_encoder: str = "resnet50"
    pretrained: str = "none"  # none | imagenet | path to a torchvision state dict (both encoders)
    upsample: str = "espcn"  # espcn | nearest
    uncertainty: bool = True
    # video: each sample's K is its video's self-calibrated camera (batch["K_norm"], video_cameras.py); net: the paper's
    # camera net on the pose features; given: the K of the data's metadata (KITTI's calibration, the synthetic truth)
    camera: str = "video"
    camera_model: str = (
        "square"  # --camera net: square (one focal length in pixels) | free (the paper: fx, fy); docs/method.md 2b
    )
    principal_point: str = "centre"  # centre (fixed) | learned (the paper)
    # video: a video whose lens bends (its camera's k1: self-calibrated, or the data's own) is trained on its frames
    # undistorted to its pinhole (data/datasets.py); pinhole: every frame as stored, any k1 ignored (to compare)
    lens: str = "video"
    pose_reading: str = (
        "plain"  # plain (the paper) | focal: pitch, yaw, t_x, t_y in units of the focal length vs its init
    )
    pose: str = "learned"  # learned | given (batch["T"]); given is for debugging data that has poses
    depth: str = (
        "learned"  # learned | given (batch["depth"], 0 = sky -> max_depth); a debugging switch for the K ladder
    )
    per_pair_intrinsics: bool = False  # keep one K per pair instead of averaging over the sample
    min_depth: float = MIN_DEPTH
    max_depth: float = MAX_DEPTH
    align_corners: bool = True
    init_depth: float | None = None  # start the depth net at this depth (m); None: sigmoid(0), i.e. ~0.2 m

    @property
    def k_from_data(self) -> bool:
        """Whether K comes with the batch (video or given) rather than from the camera net."""
        return self.camera != "net"

    def validate(self) -> None:
        check_encoder_name(self.encoder)
        check_encoder_name(self.pose_encoder)
        for name, value, allowed in [
            ("upsample", self.upsample, UPSAMPLES),
            ("camera", self.camera, CAMERA_MODES),
            ("camera_model", self.camera_model, CAMERA_MODELS),
            ("principal_point", self.principal_point, PRINCIPAL_POINTS),
            ("lens", self.lens, LENSES),
            ("pose_reading", self.pose_reading, POSE_READINGS),
            ("pose", self.pose, LEARNED_OR_GIVEN),
            ("depth", self.depth, LEARNED_OR_GIVEN),
        ]:
            if value not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, not '{value}'")
        if self.init_depth is not None and not self.min_depth < self.init_depth < self.max_depth:
            raise ConfigError(f"init_depth must lie inside the depth range ({self.min_depth}, {self.max_depth})")
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")


@dataclass
class LossOptions:
    """The loss's switches (uncertainty weighting follows the model: it applies where the depth net outputs uncertainty)."""

    automask: bool = True
    second_order: bool = True
    smoothness_weight: float = 1e-3
    sigma_min: float = SIGMA_MIN
