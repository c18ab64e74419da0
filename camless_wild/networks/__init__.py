"""Networks of CamLessMonoDepth: encoders, depth decoder, pose decoder, camera net and the full model."""

from camless_wild.networks.camera_net import CameraNet
from camless_wild.networks.depth_decoder import DepthDecoder, ESPCNUpsample, icnr_
from camless_wild.networks.encoders import ENCODERS, ResnetEncoder
from camless_wild.networks.model import CamLessModel, DepthNet, ModelOptions, PoseCameraNet
from camless_wild.networks.pose_decoder import PoseDecoder

__all__ = [
    "CameraNet",
    "DepthDecoder",
    "ESPCNUpsample",
    "icnr_",
    "ENCODERS",
    "ResnetEncoder",
    "CamLessModel",
    "DepthNet",
    "ModelOptions",
    "PoseCameraNet",
    "PoseDecoder",
]
