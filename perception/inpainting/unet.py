"""A U-Net generator for categorical BEV maps (Ronneberger et al. 2015, plain convolutions).

``levels`` resolutions: level 0 at the full grid, each deeper level at half the previous
one's side with twice its width (capped at 8 x ``width``); an encoder level is a stride-2 3x3
convolution then a 3x3 convolution, a decoder level upsamples (nearest x2), concatenates the
encoder's features of that level (skip) and applies two 3x3 convolutions; batch norm + ReLU
after every convolution but the heads. With 5 levels the bottleneck is 1/16 of the grid and
its 3x3 convolutions see about 200 cells: a hole of 100 cells is filled from its rim.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from perception.inpainting.blocks import ConvBNReLU, upsample2

__all__ = ["UNetGenerator", "unet_widths"]


def unet_widths(width: int, levels: int) -> list[int]:
    """Channels of each level: ``width * 2**i`` capped at ``8 * width``."""
    return [width * min(2**i, 8) for i in range(levels)]


class _Up(nn.Module):
    """Decoder level: nearest x2 of the deeper features, concatenated with the skip, two 3x3
    ``ConvBNReLU``.

    Shape: deep (B, cdeep, H/2, W/2), skip (B, cskip, H, W) -> (B, cskip, H, W).
    """

    def __init__(self, cdeep: int, cskip: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(ConvBNReLU(cdeep + cskip, cskip, 3), ConvBNReLU(cskip, cskip, 3))

    def forward(self, deep: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """deep (B, cdeep, H/2, W/2), skip (B, cskip, H, W) -> (B, cskip, H, W)."""
        return self.conv(torch.cat([upsample2(deep), skip], dim=1))


class UNetGenerator(nn.Module):
    """The U-Net (module docstring) with a 1x1 head to ``cout`` logits at level 0 and a 1x1
    auxiliary head at the decoder's 1/4 level (the coarsest level when ``levels`` < 3),
    bilinearly upsampled: the "coarse" output the training loss supervises beside the
    full-resolution one (deep supervision; inference uses the full-resolution logits only).

    Shape: (B, cin, H, W) -> ((B, cout, H, W) auxiliary logits, (B, cout, H, W) logits);
    H, W divisible by 2 ** (``levels`` - 1).
    """

    def __init__(self, cin: int, cout: int, width: int, levels: int) -> None:
        super().__init__()
        widths = unet_widths(width, levels)
        self.stem = nn.Sequential(ConvBNReLU(cin, width, 3), ConvBNReLU(width, width, 3))
        self.down = nn.ModuleList(
            nn.Sequential(
                ConvBNReLU(widths[i - 1], widths[i], 3, stride=2),
                ConvBNReLU(widths[i], widths[i], 3),
            )
            for i in range(1, levels)
        )
        self.up = nn.ModuleList(_Up(widths[i], widths[i - 1]) for i in range(levels - 1, 0, -1))
        self.aux_level = min(2, levels - 1)
        self.aux = nn.Conv2d(widths[self.aux_level], cout, 1)
        self.head = nn.Conv2d(width, cout, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, cin, H, W) -> (aux logits, logits), each (B, cout, H, W)."""
        h, w = x.shape[-2:]
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips.pop()
        level = len(skips)
        aux = self.aux(y) if level == self.aux_level else None
        for up in self.up:
            y = up(y, skips.pop())
            level -= 1
            if level == self.aux_level:
                aux = self.aux(y)
        assert aux is not None
        aux = F.interpolate(aux, size=(h, w), mode="bilinear", align_corners=False)
        return aux, self.head(y)
