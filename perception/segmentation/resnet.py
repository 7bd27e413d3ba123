"""ResNet-101 backbone for DeepLabv3+ (He et al. 2016, bottleneck v1.5: stride on the 3x3).

Parameter names are the usual ``conv1 / bn1 / layer1..layer4`` ones (with ``downsample.0/1``
in the first block of each stage), which is how VainF/DeepLabV3Plus-Pytorch's Cityscapes
ResNet-101 checkpoint stores them under ``backbone.``; there is no ``fc`` (the segmentation
model stops at ``layer4``). The output stride is set by replacing the last strides with
dilation: OS 16 dilates ``layer4`` (x2), OS 8 dilates ``layer3`` (x2) and ``layer4`` (x4).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ResNetBackbone", "resnet101_backbone", "LOW_LEVEL_CHANNELS", "HIGH_LEVEL_CHANNELS"]

LOW_LEVEL_CHANNELS = 256
HIGH_LEVEL_CHANNELS = 2048
_EXPANSION = 4


class _Bottleneck(nn.Module):
    def __init__(self, cin: int, planes: int, stride: int = 1,
                 downsample: nn.Module | None = None, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=dilation,
                               dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * _EXPANSION, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * _EXPANSION)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = self.downsample(x) if self.downsample is not None else x
        return self.relu(out + identity)


class ResNetBackbone(nn.Module):
    """(N,3,H,W) normalised RGB -> (low (N,256,H/4,W/4), high (N,2048,H/OS,W/OS))."""

    def __init__(self, layers: tuple[int, int, int, int], output_stride: int = 16) -> None:
        super().__init__()
        if output_stride not in (8, 16):
            raise ValueError(f"output_stride must be 8 or 16, got {output_stride}")
        dilate = (False, output_stride == 8, True)
        self._inplanes, self._dilation = 64, 1
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, layers[0])
        self.layer2 = self._make_layer(128, layers[1], stride=2, dilate=dilate[0])
        self.layer3 = self._make_layer(256, layers[2], stride=2, dilate=dilate[1])
        self.layer4 = self._make_layer(512, layers[3], stride=2, dilate=dilate[2])
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1,
                    dilate: bool = False) -> nn.Sequential:
        previous_dilation = self._dilation
        if dilate:
            self._dilation *= stride
            stride = 1
        downsample = None
        if stride != 1 or self._inplanes != planes * _EXPANSION:
            downsample = nn.Sequential(
                nn.Conv2d(self._inplanes, planes * _EXPANSION, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * _EXPANSION))
        # The first block keeps the previous dilation, the rest use the new one (as trained).
        blocks_ = [_Bottleneck(self._inplanes, planes, stride, downsample, previous_dilation)]
        self._inplanes = planes * _EXPANSION
        blocks_ += [_Bottleneck(self._inplanes, planes, dilation=self._dilation)
                    for _ in range(1, blocks)]
        return nn.Sequential(*blocks_)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        low = self.layer1(x)
        return low, self.layer4(self.layer3(self.layer2(low)))


def resnet101_backbone(output_stride: int = 16) -> ResNetBackbone:
    """ResNet-101: (3, 4, 23, 3) bottleneck blocks."""
    return ResNetBackbone((3, 4, 23, 3), output_stride)
