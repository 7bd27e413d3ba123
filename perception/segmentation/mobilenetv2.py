"""MobileNetV2 backbone for DeepLabv3+, laid out as in VainF/DeepLabV3Plus-Pytorch.

The public Cityscapes checkpoints (``best_deeplabv3plus_mobilenet_cityscapes_os16.pth``) were
trained with that repository's MobileNetV2 variant, which differs from torchvision's in ways
the weights depend on, so they are reproduced here:
- convolutions inside ``ConvBNReLU`` have no padding; each inverted-residual block instead pads
  its *input* by the 3x3 (dilated) amount before the 1x1 expansion, so the padded border goes
  through the expansion's BatchNorm + ReLU6 before the depthwise conv sees it;
- the stem conv (stride 2) has no padding at all;
- the output stride is set by turning later strides into dilation (OS 16: blocks 14-17 dilated
  by 2; OS 8: blocks 7-13 by 2 and 14-17 by 4);
- the features keep their original indices: ``low_level_features.0-3`` (stride 4, 24 channels)
  and ``high_level_features.4-17`` (320 channels); the final 1x1 conv to 1280 (index 18) and
  the ImageNet classifier are not part of the segmentation model.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["MobileNetV2Backbone", "LOW_LEVEL_CHANNELS", "HIGH_LEVEL_CHANNELS"]

LOW_LEVEL_CHANNELS = 24
HIGH_LEVEL_CHANNELS = 320
_LOW_LEVEL_END = 4  # features[0:4] are the low-level (stride-4) features
# (expansion t, channels c, repeats n, stride s) of MobileNetV2 (Sandler et al. 2018).
_SETTINGS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2),
             (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1))


class _ConvBNReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1,
                 groups: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, k, stride, 0, dilation=dilation, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU6(inplace=True),
        )


class _InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, dilation: int, expand: int) -> None:
        super().__init__()
        hidden = int(round(cin * expand))
        self.use_residual = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(_ConvBNReLU(cin, hidden, k=1))
        layers += [
            _ConvBNReLU(hidden, hidden, stride=stride, dilation=dilation, groups=hidden),
            nn.Conv2d(hidden, cout, 1, 1, 0, bias=False),
            nn.BatchNorm2d(cout),
        ]
        self.conv = nn.Sequential(*layers)
        total = 2 * dilation  # effective 3x3 kernel (1 + 2 * dilation) minus one
        self.input_padding = (total // 2, total - total // 2, total // 2, total - total // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv(F.pad(x, self.input_padding))
        return x + out if self.use_residual else out


def _features(output_stride: int) -> list[nn.Module]:
    feats: list[nn.Module] = [_ConvBNReLU(3, 32, stride=2)]
    stride_now, dilation, cin = 2, 1, 32
    for t, c, n, s in _SETTINGS:
        previous_dilation = dilation
        if stride_now == output_stride:
            stride, dilation = 1, dilation * s
        else:
            stride, stride_now = s, stride_now * s
        for i in range(n):
            # The first block of a stage keeps the previous dilation (as trained).
            if i == 0:
                feats.append(_InvertedResidual(cin, c, stride, previous_dilation, t))
            else:
                feats.append(_InvertedResidual(cin, c, 1, dilation, t))
            cin = c
    return feats


class MobileNetV2Backbone(nn.Module):
    """(N,3,H,W) normalised RGB -> (low (N,24,~H/4,~W/4), high (N,320,~H/OS,~W/OS))."""

    def __init__(self, output_stride: int = 16) -> None:
        super().__init__()
        if output_stride not in (8, 16):
            raise ValueError(f"output_stride must be 8 or 16, got {output_stride}")
        feats = _features(output_stride)
        self.low_level_features = nn.Sequential(
            OrderedDict((str(i), m) for i, m in enumerate(feats[:_LOW_LEVEL_END])))
        self.high_level_features = nn.Sequential(
            OrderedDict((str(i), m) for i, m in enumerate(feats) if i >= _LOW_LEVEL_END))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = self.low_level_features(x)
        return low, self.high_level_features(low)
