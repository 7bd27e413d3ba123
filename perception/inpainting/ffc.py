"""A LaMa-style generator for categorical BEV maps: fast Fourier convolution residual blocks.

LaMa (Suvorov et al., "Resolution-robust Large Mask Inpainting with Fourier Convolutions",
WACV 2022) is made for large masks: its residual blocks mix a local 3x3 convolution branch
with a *spectral* branch that applies a 1x1 convolution to the real FFT of the whole feature
map, so every block sees the entire grid (an image-wide receptive field from the first block),
which a map that is 75-85 % hole needs to carry the observed structure across the hole.

Layers (``FFCGenerator``): a 5x5 stem at full resolution, ``downsamples`` stride-2 3x3
convolutions doubling the width, ``blocks`` FFC residual blocks at the bottleneck, then as
many nearest-upsampling 3x3 convolutions back to full resolution and a 3x3 head to the 19
logits; batch norm + ReLU after every convolution but the heads (the paper's choice).
Compared with the paper: 5x5 / 3x3 instead of 7x7 stem and head, resize-convolutions instead
of transposed ones, no local Fourier unit (big-LaMa's setting), and the sum of the paper's
local->local and global->local convolutions computed as one convolution over the whole
feature map (the same function: a convolution of concatenated channels is the sum of the
per-part convolutions).

The FFT runs in float32 with autocast off (torch.fft has no bfloat16 kernels), ``norm="ortho"``
so the spectrum's scale does not depend on the grid size. ONNX: the TorchScript exporter has
no ``aten::fft_rfft2``; ``runtime.export_onnx`` uses the dynamo exporter (ONNX ``DFT``,
opset 18) for this architecture.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from perception.inpainting.blocks import ConvBNReLU, upsample2

__all__ = ["FourierUnit", "SpectralTransform", "FFC", "FFCResBlock", "FFCGenerator"]


class FourierUnit(nn.Module):
    """1x1 convolution in the frequency domain of the whole map.

    rfft2 (ortho) -> real and imaginary parts stacked as 2C channels -> 1x1 conv (no bias),
    batch norm, ReLU -> back to complex -> irfft2 to the input's grid.

    Shape: (B, C, H, W) -> (B, C, H, W); any H, W.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, 2 * channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(2 * channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        h, w = x.shape[-2:]
        with torch.autocast(x.device.type, enabled=False):
            f = torch.fft.rfft2(x.float(), norm="ortho")  # (B, C, H, W // 2 + 1) complex
            y = torch.cat([f.real, f.imag], dim=1)
            y = F.relu(self.bn(self.conv(y)))
            re, im = y.chunk(2, dim=1)
            return torch.fft.irfft2(torch.complex(re, im), s=(h, w), norm="ortho")


class SpectralTransform(nn.Module):
    """The global branch's global->global path: 1x1 conv to half width (BN, ReLU), a
    ``FourierUnit`` with a residual, 1x1 conv back to ``cout``.

    Shape: (B, cin, H, W) -> (B, cout, H, W).
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        mid = max(1, cout // 2)
        self.reduce = ConvBNReLU(cin, mid, 1)
        self.fourier = FourierUnit(mid)
        self.expand = nn.Conv2d(mid, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B, cout, H, W)."""
        y = self.reduce(x)
        return self.expand(y + self.fourier(y).to(y.dtype))


class FFC(nn.Module):
    """Fast Fourier convolution with batch norm and ReLU on both branches.

    The channels are split: the first ``local`` are the local branch, the last ``global_`` the
    global one (``global_ = round(channels * global_ratio)``). Local out = a ``kernel`` conv of
    all channels (= local->local + global->local); global out = a ``kernel`` conv of the local
    channels + ``SpectralTransform`` of the global ones.

    Shape: (B, channels, H, W) -> (B, channels, H, W).
    """

    def __init__(self, channels: int, global_ratio: float, kernel: int = 3) -> None:
        super().__init__()
        self.global_ = min(channels - 1, max(1, round(channels * global_ratio)))
        self.local = channels - self.global_
        pad = (kernel - 1) // 2
        self.to_local = nn.Conv2d(channels, self.local, kernel, padding=pad, bias=False)
        self.local_to_global = nn.Conv2d(self.local, self.global_, kernel, padding=pad, bias=False)
        self.spectral = SpectralTransform(self.global_, self.global_)
        self.bn_local = nn.BatchNorm2d(self.local)
        self.bn_global = nn.BatchNorm2d(self.global_)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, channels, H, W) -> (B, channels, H, W)."""
        xl, xg = x[:, : self.local], x[:, self.local :]
        yl = self.to_local(x)
        yg = self.local_to_global(xl) + self.spectral(xg)
        return torch.cat([F.relu(self.bn_local(yl)), F.relu(self.bn_global(yg))], dim=1)


class FFCResBlock(nn.Module):
    """Two ``FFC`` layers with a residual connection (LaMa's ``FFCResnetBlock``).

    Shape: (B, C, H, W) -> (B, C, H, W).
    """

    def __init__(self, channels: int, global_ratio: float) -> None:
        super().__init__()
        self.ffc1 = FFC(channels, global_ratio)
        self.ffc2 = FFC(channels, global_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        return x + self.ffc2(self.ffc1(x))


class FFCGenerator(nn.Module):
    """Stem, ``downsamples`` stride-2 convs, ``blocks`` FFC residual blocks, as many
    upsampling convs, 3x3 head (module docstring). Also a 1x1 auxiliary head on the bottleneck,
    bilinearly upsampled: the "coarse" output that the training loss supervises beside the
    full-resolution one (deep supervision; inference uses the full-resolution logits only).

    Shape: (B, cin, H, W) -> ((B, cout, H, W) auxiliary logits, (B, cout, H, W) logits);
    H, W divisible by 2 ** ``downsamples``.
    """

    def __init__(
        self, cin: int, cout: int, width: int, downsamples: int, blocks: int, global_ratio: float
    ) -> None:
        super().__init__()
        widths = [width * 2**i for i in range(downsamples + 1)]
        self.stem = ConvBNReLU(cin, width, 5)
        self.down = nn.Sequential(
            *(ConvBNReLU(widths[i], widths[i + 1], 3, stride=2) for i in range(downsamples))
        )
        self.blocks = nn.Sequential(*(FFCResBlock(widths[-1], global_ratio) for _ in range(blocks)))
        self.aux = nn.Conv2d(widths[-1], cout, 1)
        self.up = nn.ModuleList(
            ConvBNReLU(widths[i + 1], widths[i], 3) for i in reversed(range(downsamples))
        )
        self.head = nn.Conv2d(width, cout, 3, padding=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, cin, H, W) -> (aux logits, logits), each (B, cout, H, W)."""
        h, w = x.shape[-2:]
        y = self.blocks(self.down(self.stem(x)))
        aux = F.interpolate(self.aux(y), size=(h, w), mode="bilinear", align_corners=False)
        for up in self.up:
            y = up(upsample2(y))
        return aux, self.head(y)
