"""ResNet and ResNeXt (He et al. 2016, Xie et al. 2017) with torchvision's layout, so that torchvision's ImageNet state
dicts load into them and a seed gives the same initial weights as torchvision's constructors (tests/test_networks.py
compares both, weight for weight). Ours, not torchvision's, because importing torchvision imports torch._dynamo
(about 2 s of every CLI process's start on 2 cores); torchvision is imported only to download ImageNet weights."""

from __future__ import annotations

import torch
import torch.nn as nn

from camless_wild.networks.matmul_conv import Conv2d


def _conv3x3(cin: int, cout: int, stride: int = 1, groups: int = 1) -> nn.Conv2d:
    return Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, groups=groups, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None, **_):
        super().__init__()
        # attributes in torchvision's order: modules() visits them so, and the init below consumes the RNG so
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        # the shortcut after the main branch, as torchvision computes it: where x also feeds the decoder autograd sums
        # its three gradients in torchvision's order, and training is bit for bit torchvision's (the shortcut first
        # drifted in the last bits from step 3 of the demo and ended at abs_rel 0.1777 instead of 0.1817)
        out += x if self.downsample is None else self.downsample(x)
        return self.relu(out)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(
        self,
        cin: int,
        planes: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        groups: int = 1,
        base_width: int = 64,
    ):
        super().__init__()
        width = int(planes * (base_width / 64.0)) * groups
        self.conv1 = _conv1x1(cin, width)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride, groups)  # the stride on the 3x3 (torchvision's "ResNet V1.5")
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = _conv1x1(width, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        out += x if self.downsample is None else self.downsample(x)  # after the main branch (BasicBlock says why)
        return self.relu(out)


class ResNet(nn.Module):
    """conv1 (7x7/2), bn1, relu, maxpool (3x3/2), layer1..4, and the ImageNet head (avgpool, fc) that encoders drop."""

    def __init__(self, block: type, layers: list[int], groups: int = 1, width_per_group: int = 64):
        super().__init__()
        self._block, self._groups, self._width, self._cin = block, groups, width_per_group, 64
        self.conv1 = Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._layer(64, layers[0])
        self.layer2 = self._layer(128, layers[1], stride=2)
        self.layer3 = self._layer(256, layers[2], stride=2)
        self.layer4 = self._layer(512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * block.expansion, 1000)  # built (it draws from the RNG) so that the init matches
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        out = planes * self._block.expansion
        downsample = None
        if stride != 1 or self._cin != out:
            downsample = nn.Sequential(_conv1x1(self._cin, out, stride), nn.BatchNorm2d(out))
        kw = dict(groups=self._groups, base_width=self._width)
        layers = [self._block(self._cin, planes, stride, downsample, **kw)]
        self._cin = out
        layers += [self._block(out, planes, **kw) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


# name -> (block, blocks per layer, groups, width per group): the architectures of torchvision's constructors
ARCHITECTURES: dict[str, tuple[type, list[int], int, int]] = {
    "resnet18": (BasicBlock, [2, 2, 2, 2], 1, 64),
    "resnet34": (BasicBlock, [3, 4, 6, 3], 1, 64),
    "resnet50": (Bottleneck, [3, 4, 6, 3], 1, 64),
    "resnet101": (Bottleneck, [3, 4, 23, 3], 1, 64),
    "resnext50_32x4d": (Bottleneck, [3, 4, 6, 3], 32, 4),
    "resnext101_32x8d": (Bottleneck, [3, 4, 23, 3], 32, 8),
}


def resnet(name: str) -> ResNet:
    """A randomly initialised network of torchvision's `torchvision.models.<name>(weights=None)`."""
    block, layers, groups, width = ARCHITECTURES[name]
    return ResNet(block, layers, groups, width)
