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
no ``aten::fft_rfft2``; for the export (``runtime.export_onnx``, one graph per grid shape) the
FFTs are computed as products with the DFT matrices of that shape (``use_matmul_dft``,
``rfft2_matmul`` / ``irfft2_matmul``: the same function up to float rounding).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from perception.inpainting.blocks import ConvBNReLU, upsample2

__all__ = [
    "FourierUnit",
    "SpectralTransform",
    "FFC",
    "FFCResBlock",
    "FFCGenerator",
    "dft_matrices",
    "rfft2_matmul",
    "irfft2_matmul",
    "use_matmul_dft",
]


def dft_matrices(n: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos, sin) of the orthonormal DFT of length ``n``: (n, n) float32 each,
    ``cos[j, k] = cos(2 pi j k / n) / sqrt(n)`` (sin alike)."""
    j = torch.arange(n, dtype=torch.float64, device=device)
    angle = 2.0 * math.pi * torch.outer(j, j) / n
    scale = 1.0 / math.sqrt(n)
    return (torch.cos(angle) * scale).float(), (torch.sin(angle) * scale).float()


def rfft2_matmul(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.fft.rfft2(x, norm="ortho")`` as matrix products: (B, C, H, W) real ->
    (real, imag) parts, (B, C, H, W // 2 + 1) each. Plain MatMuls, so the TorchScript ONNX
    exporter takes it (the matrices become constants of the per-shape graph)."""
    h, w = x.shape[-2:]
    k = w // 2 + 1
    cw, sw = dft_matrices(w, x.device)
    ch, sh = dft_matrices(h, x.device)
    a = x @ cw[:, :k]  # the real FFT along W
    b = -(x @ sw[:, :k])
    return ch @ a + sh @ b, ch @ b - sh @ a  # then the complex DFT along H


def irfft2_matmul(re: torch.Tensor, im: torch.Tensor, w: int) -> torch.Tensor:
    """``torch.fft.irfft2(torch.complex(re, im), s=(H, w), norm="ortho")`` as matrix products:
    (B, C, H, w // 2 + 1) each -> (B, C, H, w). Like ``irfft2``, the imaginary parts of the
    zero and Nyquist columns are ignored."""
    h, k = re.shape[-2:]
    ch, sh = dft_matrices(h, re.device)
    cw, sw = dft_matrices(w, re.device)
    zr = ch @ re - sh @ im  # the inverse complex DFT along H
    zi = ch @ im + sh @ re
    weight = torch.full((k, 1), 2.0, device=re.device)
    weight[0] = 1.0
    if w % 2 == 0:
        weight[-1] = 1.0
    return zr @ (weight * cw[:k]) - zi @ (weight * sw[:k])


def use_matmul_dft(module: nn.Module, enabled: bool = True) -> nn.Module:
    """Switch every ``FourierUnit`` in ``module`` to the matrix-product DFT (the same function;
    for export: ``runtime.export_onnx``) or back to ``torch.fft``; returns ``module``."""
    for m in module.modules():
        if isinstance(m, FourierUnit):
            m.matmul_dft = enabled
    return module


class FourierUnit(nn.Module):
    """1x1 convolution in the frequency domain of the whole map.

    rfft2 (ortho) -> real and imaginary parts stacked as 2C channels -> 1x1 conv (no bias),
    batch norm, ReLU -> back to complex -> irfft2 to the input's grid. ``matmul_dft``: the
    transforms as matrix products (``rfft2_matmul``; the same function, O(HW(H+W)) instead of
    O(HW log HW); set by ``use_matmul_dft`` for the ONNX export).

    Shape: (B, C, H, W) -> (B, C, H, W); any H, W.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, 2 * channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(2 * channels)
        self.matmul_dft = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        h, w = x.shape[-2:]
        with torch.autocast(x.device.type, enabled=False):
            x = x.float()
            if self.matmul_dft:
                re, im = rfft2_matmul(x)
            else:
                f = torch.fft.rfft2(x, norm="ortho")  # (B, C, H, W // 2 + 1) complex
                re, im = f.real, f.imag
            y = F.relu(self.bn(self.conv(torch.cat([re, im], dim=1))))
            re, im = y.chunk(2, dim=1)
            if self.matmul_dft:
                return irfft2_matmul(re, im, w)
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
