"""PSMNet, the stacked-hourglass variant (Chang & Chen, "Pyramid Stereo Matching Network", 2018).

Written here so that the officially released checkpoints (JiaRenChang/PSMNet: KITTI 2015,
KITTI 2012, Scene Flow, and the 2021 torch-1.8.1 Scene Flow model) load unchanged: module and
parameter names follow ``models/stackhourglass.py`` / ``models/submodule.py`` of that repository,
so the state dict (after dropping DataParallel's ``module.`` prefix) maps key for key:
``feature_extraction.firstconv.0.0.weight``, ``dres2.conv5.0.weight``, ``classif3.2.weight``...
5,224,768 parameters; 514 state-dict entries = 429 parameters and BatchNorm running statistics
+ 85 ``num_batches_tracked`` counters (one per BatchNorm layer). Files written by torch < 0.4.1
lack the counters (429 entries); both load (the counter is unused in eval mode).

Facts the released files depend on (kept on purpose, they are part of the trained function):
- ``dres4`` gets ``pre1`` (not ``pre2``) as its skip input, as in the released code;
- the three classifier outputs are summed in cascade (cost2 += cost1, cost3 += cost2);
- similarity, not cost: ``softmax(+c)`` over disparities, then the expectation of the disparity;
- pyramid pooling windows 64/32/16/8 at 1/4 resolution: inputs must be >= 256 px both ways;
- upsampling ``align_corners`` differs per release: the 2018 checkpoints were trained with the
  pre-0.4.1 ``F.upsample`` behaviour (``align_corners=True``, which the upstream README tells
  users to add), the 2021 torch-1.8.1 model with the later default (``False``).

Input convention (upstream ``Test_img.py``): RGB in [0, 1], ImageNet mean/std normalised, zero
padded (after normalisation) at the top and right to a multiple of 16, prediction cropped back.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.checkpoint import extract_state_dict, load_checkpoint, load_state_dict_checked
from perception.normalize import imagenet_tensor

__all__ = [
    "PSMNet",
    "load_psmnet",
    "psmnet_disparity",
    "prepare_pair",
    "MIN_SIZE",
]

# The coarsest pyramid-pooling window is 64x64 at 1/4 resolution.
MIN_SIZE = 256


def _convbn(cin: int, cout: int, k: int, stride: int, pad: int, dilation: int) -> nn.Sequential:
    # Upstream uses padding=dilation for dilated convs, else ``pad``.
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=dilation if dilation > 1 else pad,
                  dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    )


def _convbn3d(cin: int, cout: int, k: int, stride: int, pad: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, k, stride=stride, padding=pad, bias=False),
        nn.BatchNorm3d(cout),
    )


class _BasicBlock(nn.Module):
    """Residual block without a final ReLU (as released)."""

    def __init__(self, cin: int, cout: int, stride: int, downsample: nn.Module | None,
                 pad: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_convbn(cin, cout, 3, stride, pad, dilation),
                                   nn.ReLU(inplace=True))
        self.conv2 = _convbn(cout, cout, 3, 1, pad, dilation)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.conv1(x))
        if self.downsample is not None:
            x = self.downsample(x)
        return out + x


class _FeatureExtraction(nn.Module):
    """Shared 2-D CNN + spatial pyramid pooling; (N,3,H,W) -> (N,32,H/4,W/4)."""

    def __init__(self, align_corners: bool) -> None:
        super().__init__()
        self.align_corners = align_corners
        self._inplanes = 32
        self.firstconv = nn.Sequential(
            _convbn(3, 32, 3, 2, 1, 1), nn.ReLU(inplace=True),
            _convbn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True),
            _convbn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True),
        )
        self.layer1 = self._make_layer(32, 3, 1, 1, 1)
        self.layer2 = self._make_layer(64, 16, 2, 1, 1)
        self.layer3 = self._make_layer(128, 3, 1, 1, 1)
        self.layer4 = self._make_layer(128, 3, 1, 1, 2)
        for i, size in enumerate((64, 32, 16, 8), start=1):
            setattr(self, f"branch{i}", nn.Sequential(
                nn.AvgPool2d((size, size), stride=(size, size)),
                _convbn(128, 32, 1, 1, 0, 1), nn.ReLU(inplace=True)))
        self.lastconv = nn.Sequential(
            _convbn(320, 128, 3, 1, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(128, 32, kernel_size=1, padding=0, stride=1, bias=False),
        )

    def _make_layer(self, planes: int, blocks: int, stride: int, pad: int,
                    dilation: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self._inplanes, planes, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(planes))
        layers = [_BasicBlock(self._inplanes, planes, stride, downsample, pad, dilation)]
        self._inplanes = planes
        layers += [_BasicBlock(planes, planes, 1, None, pad, dilation) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layer1(self.firstconv(x))
        raw = self.layer2(x)
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[2:]
        # Concatenation order as released: raw, skip, then the pyramid from fine to coarse.
        pyramid = [
            F.interpolate(getattr(self, f"branch{i}")(skip), size=size, mode="bilinear",
                          align_corners=self.align_corners)
            for i in (4, 3, 2, 1)
        ]
        return self.lastconv(torch.cat([raw, skip, *pyramid], dim=1))


class _Hourglass(nn.Module):
    """3-D encoder-decoder over the cost volume; returns (out, pre, post) for the next stack."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_convbn3d(c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = _convbn3d(2 * c, 2 * c, 3, 1, 1)
        self.conv3 = nn.Sequential(_convbn3d(2 * c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(_convbn3d(2 * c, 2 * c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, 2 * c, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(2 * c))
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, c, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(c))

    def forward(self, x: torch.Tensor, presqu: torch.Tensor | None,
                postsqu: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre + postsqu if postsqu is not None else pre)
        out = self.conv4(self.conv3(pre))
        post = F.relu(self.conv5(out) + (presqu if presqu is not None else pre))
        return self.conv6(post), pre, post


def _classifier(c: int) -> nn.Sequential:
    return nn.Sequential(_convbn3d(c, c, 3, 1, 1), nn.ReLU(inplace=True),
                         nn.Conv3d(c, 1, kernel_size=3, padding=1, stride=1, bias=False))


class PSMNet(nn.Module):
    """Stacked-hourglass PSMNet. ``forward(left, right)`` takes normalised (N,3,H,W) images
    with H, W multiples of 16 and >= 256, and returns (N,1,H,W) disparity in pixels (in
    training mode the three intermediate predictions, as upstream, for deep supervision).

    ``maxdisp`` (a multiple of 16; 192 for the released models) fixes the disparity range
    [0, maxdisp) but no weights, so any value loads from the same file.
    """

    def __init__(self, maxdisp: int = 192, align_corners: bool = True) -> None:
        super().__init__()
        if maxdisp <= 0 or maxdisp % 16:
            raise ValueError(f"maxdisp must be a positive multiple of 16, got {maxdisp}")
        self.maxdisp = maxdisp
        self.align_corners = align_corners
        self.feature_extraction = _FeatureExtraction(align_corners)
        self.dres0 = nn.Sequential(_convbn3d(64, 32, 3, 1, 1), nn.ReLU(inplace=True),
                                   _convbn3d(32, 32, 3, 1, 1), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(_convbn3d(32, 32, 3, 1, 1), nn.ReLU(inplace=True),
                                   _convbn3d(32, 32, 3, 1, 1))
        self.dres2 = _Hourglass(32)
        self.dres3 = _Hourglass(32)
        self.dres4 = _Hourglass(32)
        self.classif1 = _classifier(32)
        self.classif2 = _classifier(32)
        self.classif3 = _classifier(32)
        self._init_weights()

    def _init_weights(self) -> None:
        # He-normal over fan-out, BN at identity: the initialisation the released models used.
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Conv3d):
                n = math.prod(m.kernel_size) * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
            elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _cost_volume(self, ref: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        """Concatenation volume (N, 2C, maxdisp/4, H/4, W/4); zero where x < d."""
        n, c, h, w = ref.shape
        cost = ref.new_zeros((n, 2 * c, self.maxdisp // 4, h, w))
        for d in range(self.maxdisp // 4):
            cost[:, :c, d, :, d:] = ref[:, :, :, d:]
            cost[:, c:, d, :, d:] = tgt[:, :, :, : w - d]
        return cost

    def _regress(self, cost: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        cost = F.interpolate(cost, size=(self.maxdisp, *size), mode="trilinear",
                             align_corners=self.align_corners)
        prob = F.softmax(cost.squeeze(1), dim=1)
        disp = torch.arange(self.maxdisp, dtype=prob.dtype, device=prob.device)
        return (prob * disp.view(1, -1, 1, 1)).sum(dim=1, keepdim=True)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        h, w = left.shape[2:]
        if h % 16 or w % 16 or h < MIN_SIZE or w < MIN_SIZE:
            raise ValueError(f"PSMNet input must be >= {MIN_SIZE} px and a multiple of 16 both "
                             f"ways, got {h}x{w} (use psmnet_disparity, which pads)")
        cost = self._cost_volume(self.feature_extraction(left), self.feature_extraction(right))
        cost0 = self.dres0(cost)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre1, post2)  # pre1, as in the released model
        out3 = out3 + cost0
        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        if self.training:
            return tuple(self._regress(c, (h, w)) for c in (cost1, cost2, cost3))
        return self._regress(cost3, (h, w))


def load_psmnet(
    path: str | Path,
    maxdisp: int = 192,
    align_corners: bool = True,
    device: str | torch.device = "cpu",
) -> PSMNet:
    """A released PSMNet checkpoint -> model in eval mode on ``device``.

    The file is a dict with ``state_dict`` (keys prefixed ``module.``), possibly in torch's
    legacy format and holding CUDA tensors (loaded through ``map_location=device``).
    ``align_corners``: True for the 2018 releases (KITTI 2012/2015, Scene Flow), False for the
    2021 torch-1.8.1 Scene Flow model and for models trained in this project with torch >= 1.x.
    Raises ``FileNotFoundError`` / ``ValueError`` naming the file and the first bad key.
    """
    device = torch.device(device)
    obj = load_checkpoint(path, map_location=device)
    state = extract_state_dict(obj, path, keys=("state_dict",))
    model = PSMNet(maxdisp=maxdisp, align_corners=align_corners)
    load_state_dict_checked(model, state, path)
    return model.to(device).eval()


def _pad_to(n: int) -> int:
    """Smallest size >= max(n, MIN_SIZE) that is a multiple of 16."""
    return max(-(-n // 16) * 16, MIN_SIZE)


def prepare_pair(left_rgb: np.ndarray, right_rgb: np.ndarray
                 ) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Normalise and zero-pad a pair -> (left (1,3,H',W'), right, top_pad, right_pad)."""
    left = imagenet_tensor(left_rgb, "left image")
    right = imagenet_tensor(right_rgb, "right image")
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {tuple(left_rgb.shape)} vs "
                         f"{tuple(right_rgb.shape)}")
    h, w = left.shape[1:]
    top, rpad = _pad_to(h) - h, _pad_to(w) - w
    pad = (0, rpad, top, 0)
    return F.pad(left, pad)[None], F.pad(right, pad)[None], top, rpad


def psmnet_disparity(model: PSMNet, left_rgb: np.ndarray, right_rgb: np.ndarray) -> np.ndarray:
    """Left-image disparity (H, W) float32 in pixels for an (H, W, 3) uint8 RGB pair.

    Pads at the top and right to a multiple of 16 (and >= 256), runs on the model's device,
    crops back. Disparity in [0, maxdisp); every pixel gets a value (no invalid marker).
    """
    left, right, top, _ = prepare_pair(left_rgb, right_rgb)
    h, w = left_rgb.shape[:2]
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            disp = model(left.to(dev), right.to(dev))
    finally:
        model.train(was_training)
    return disp[0, 0, top: top + h, :w].float().cpu().numpy()
