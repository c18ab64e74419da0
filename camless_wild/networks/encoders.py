"""ResNet / ResNeXt encoders (torchvision's layout, networks/resnet.py), returning the 5 feature levels of the U-Net."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import torch
import torch.nn as nn

from camless_wild import options
from camless_wild.errors import WeightsError
from camless_wild.networks.matmul_conv import Conv2d
from camless_wild.networks.resnet import resnet
from camless_wild.options import check_encoder_name

# name -> (torchvision's ImageNet weights enum, feature channels), in the order of options.ENCODERS
_SPECS: dict[str, tuple] = {
    "resnet18": ("ResNet18_Weights", [64, 64, 128, 256, 512]),
    "resnet34": ("ResNet34_Weights", [64, 64, 128, 256, 512]),
    "resnet50": ("ResNet50_Weights", [64, 256, 512, 1024, 2048]),
    "resnet101": ("ResNet101_Weights", [64, 256, 512, 1024, 2048]),
    "resnext50_32x4d": ("ResNeXt50_32X4D_Weights", [64, 256, 512, 1024, 2048]),
    "resnext101_32x8d": ("ResNeXt101_32X8D_Weights", [64, 256, 512, 1024, 2048]),
}

ENCODERS: dict[str, tuple] = {name: _SPECS[name] for name in options.ENCODERS}

IMAGENET_MEAN = 0.45
IMAGENET_STD = 0.225
DOWNLOAD_TIMEOUT_S = 20.0


def imagenet_state_dict(name: str) -> dict[str, torch.Tensor]:
    """ImageNet weights through torchvision's weights API (cached in TORCH_HOME); a clear error offline."""
    check_encoder_name(name)
    try:
        import torchvision.models as tvm  # here only: importing torchvision costs ~2 s (networks/resnet.py)
    except Exception as e:  # missing, or built for another torch ("operator torchvision::nms does not exist")
        raise WeightsError(
            f"--pretrained imagenet needs torchvision, which cannot be imported here ({type(e).__name__}: "
            f"{str(e).splitlines()[0] if str(e) else ''}); install the torchvision release made for torch "
            f"{torch.__version__.split('+')[0]}, or pass a weights file with --pretrained PATH, or --pretrained none"
        ) from None
    weights = getattr(tvm, ENCODERS[name][0]).IMAGENET1K_V1
    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(DOWNLOAD_TIMEOUT_S)
    try:
        return weights.get_state_dict(progress=False, check_hash=True)
    except Exception as e:  # URLError, timeouts, hash mismatch, ...
        raise WeightsError(
            f"could not download ImageNet weights for {name} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
            f"download {weights.url} on a machine with internet and pass the file with --pretrained PATH, "
            f"or put it in {Path(torch.hub.get_dir()) / 'checkpoints'}, or use --pretrained none"
        ) from None
    finally:
        socket.setdefaulttimeout(old)


def load_state_dict_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """A torchvision-style state dict from a local file (also accepts {'state_dict': ...} wrappers)."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"pretrained weights file not found: {p}; pass an existing .pth file, 'imagenet' or 'none'")
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(
            f"cannot read weights file {p} ({type(e).__name__}); it must be a torch state dict saved with torch.save"
        ) from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WeightsError(f"weights file {p} does not hold a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in sd.items()}


class ResnetEncoder(nn.Module):
    """A ResNet/ResNeXt of torchvision's layout without fc; input [B, 3*num_input_images, H, W] in [0,1].

    Returns 5 features at 1/2 (conv1+bn+relu), 1/4 (layer1), 1/8, 1/16, 1/32 of the input.
    """

    def __init__(self, name: str = "resnext50_32x4d", pretrained: str = "none", num_input_images: int = 1):
        super().__init__()
        check_encoder_name(name)
        _, channels = ENCODERS[name]
        self.name = name
        self.num_ch_enc = list(channels)
        self.num_input_images = num_input_images
        net = resnet(name)
        if num_input_images > 1:
            net.conv1 = Conv2d(3 * num_input_images, 64, kernel_size=7, stride=2, padding=3, bias=False)
            nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
        del net.fc
        net.fc = None
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4
        if pretrained and pretrained != "none":
            sd = imagenet_state_dict(name) if pretrained == "imagenet" else load_state_dict_file(pretrained)
            self.load_pretrained(sd, source=pretrained)

    def load_pretrained(self, state_dict: dict[str, torch.Tensor], source: str = "weights") -> None:
        """Load a 3-channel torchvision state dict; conv1 for n images is cat([w]*n, dim=1) / n."""
        sd = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}
        w = sd.get("conv1.weight")
        if w is not None and self.num_input_images > 1 and w.shape[1] == 3:
            sd["conv1.weight"] = torch.cat([w] * self.num_input_images, 1) / self.num_input_images
        own = self.state_dict()
        missing = [k for k in own if k not in sd]
        wrong = [k for k in own if k in sd and sd[k].shape != own[k].shape]
        if missing or wrong:
            detail = (
                f"{len(missing)} missing (e.g. {missing[:2]})"
                if missing
                else f"{len(wrong)} with other shapes (e.g. {wrong[:2]})"
            )
            raise WeightsError(
                f"pretrained {source} does not fit encoder {self.name}: {detail}; pass weights of a torchvision {self.name}"
            )
        self.load_state_dict({k: sd[k] for k in own})

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - IMAGENET_MEAN) / IMAGENET_STD
        if self.conv1.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)  # the model was moved to NHWC: feed it NHWC
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]
