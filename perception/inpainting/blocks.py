"""Small building blocks of the inpainting networks: conv + ELU without normalisation (DeepFill
v1 style, ``model``), conv + batch norm + ReLU (the LaMa-style ``ffc`` and the ``unet``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["ConvELU", "UpConv", "DilatedStack", "ConvBNReLU", "upsample2"]


class ConvELU(nn.Module):
    """Convolution with "same" padding, then ELU (or ReLU / nothing).

    Args:
        cin, cout: channels in and out.
        kernel: odd kernel size. stride: 1 or 2 (2 halves the grid). dilation: the rate.
        act: ``"elu"`` (the paper's), ``"relu"`` (before the contextual attention) or ``None``.

    Shape: (B, cin, H, W) -> (B, cout, H / stride, W / stride); H, W divisible by ``stride``.
    """

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: int = 3,
        stride: int = 1,
        dilation: int = 1,
        act: str | None = "elu",
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            cin, cout, kernel, stride=stride, padding=dilation * (kernel - 1) // 2,
            dilation=dilation,
        )
        if act not in ("elu", "relu", None):
            raise ValueError(f"unknown activation {act!r}")
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B, cout, H/stride, W/stride)."""
        y = self.conv(x)
        if self.act == "elu":
            return F.elu(y)
        if self.act == "relu":
            return F.relu(y)
        return y


class UpConv(nn.Module):
    """Nearest x2 upsampling then a 3x3 ConvELU (the paper's resize-convolution).

    Shape: (B, cin, H, W) -> (B, cout, 2H, 2W).
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv = ConvELU(cin, cout, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B, cout, 2H, 2W)."""
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class DilatedStack(nn.Sequential):
    """3x3 ConvELUs with growing dilation rates (2, 4, 8, 16 in the paper), width kept.

    Shape: (B, C, H, W) -> (B, C, H, W).
    """

    def __init__(self, channels: int, rates: Sequence[int]) -> None:
        super().__init__(*(ConvELU(channels, channels, 3, dilation=r) for r in rates))


class ConvBNReLU(nn.Sequential):
    """Convolution with "same" padding (no bias), ``BatchNorm2d``, ReLU.

    Args:
        cin, cout: channels in and out. kernel: odd kernel size. stride: 1 or 2.

    Shape: (B, cin, H, W) -> (B, cout, H / stride, W / stride); H, W divisible by ``stride``.
    """

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )


def upsample2(x: torch.Tensor) -> torch.Tensor:
    """Nearest x2 upsampling: (B, C, H, W) -> (B, C, 2H, 2W)."""
    return F.interpolate(x, scale_factor=2.0, mode="nearest")
