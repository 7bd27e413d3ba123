"""Atrous spatial pyramid pooling and the DeepLabv3+ decoder head (Chen et al. 2017, 2018).

Names follow VainF/DeepLabV3Plus-Pytorch (``DeepLabHeadV3Plus``): ``project`` (low-level
1x1 to 48 channels), ``aspp.convs.0-4`` (1x1, three dilated 3x3, image pooling),
``aspp.project`` (1x1 over the 5x256 concatenation, dropout 0.1), ``classifier.{0,1,3}``
(3x3 conv 304->256 + BN, ReLU at 2, 1x1 conv to the classes with a bias).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ASPP", "DeepLabV3PlusHead", "aspp_rates"]

ASPP_CHANNELS = 256
LOW_LEVEL_PROJECT = 48


def aspp_rates(output_stride: int) -> tuple[int, int, int]:
    """Dilation rates of the three 3x3 ASPP branches: (6, 12, 18) at OS 16, doubled at OS 8."""
    if output_stride == 16:
        return (6, 12, 18)
    if output_stride == 8:
        return (12, 24, 36)
    raise ValueError(f"output_stride must be 8 or 16, got {output_stride}")


def _conv_bn_relu(cin: int, cout: int, k: int, dilation: int = 1) -> list[nn.Module]:
    pad = 0 if k == 1 else dilation
    return [nn.Conv2d(cin, cout, k, padding=pad, dilation=dilation, bias=False),
            nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class _ImagePooling(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(nn.AdaptiveAvgPool2d(1), *_conv_bn_relu(cin, cout, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(super().forward(x), size=x.shape[-2:], mode="bilinear",
                             align_corners=False)


class ASPP(nn.Module):
    """(N,C,h,w) -> (N,256,h,w)."""

    def __init__(self, cin: int, rates: tuple[int, int, int]) -> None:
        super().__init__()
        c = ASPP_CHANNELS
        self.convs = nn.ModuleList(
            [nn.Sequential(*_conv_bn_relu(cin, c, 1))]
            + [nn.Sequential(*_conv_bn_relu(cin, c, 3, r)) for r in rates]
            + [_ImagePooling(cin, c)]
        )
        self.project = nn.Sequential(*_conv_bn_relu(5 * c, c, 1), nn.Dropout(0.1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(torch.cat([conv(x) for conv in self.convs], dim=1))


class DeepLabV3PlusHead(nn.Module):
    """(low (N,Cl,h4,w4), high (N,Ch,h,w)) -> logits (N, num_classes, h4, w4)."""

    def __init__(self, high_channels: int, low_channels: int, num_classes: int,
                 rates: tuple[int, int, int]) -> None:
        super().__init__()
        self.project = nn.Sequential(*_conv_bn_relu(low_channels, LOW_LEVEL_PROJECT, 1))
        self.aspp = ASPP(high_channels, rates)
        self.classifier = nn.Sequential(
            nn.Conv2d(LOW_LEVEL_PROJECT + ASPP_CHANNELS, 256, 3, padding=1, bias=False),
            nn.BatchNorm2d(256),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, num_classes, 1),
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        low = self.project(low)
        high = F.interpolate(self.aspp(high), size=low.shape[2:], mode="bilinear",
                             align_corners=False)
        return self.classifier(torch.cat([low, high], dim=1))
