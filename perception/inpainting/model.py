"""The inpainting network for categorical BEV maps: ``InpaintNet`` builds the architecture
that ``InpaintConfig.arch`` names around one input encoding and one output contract.

``arch="deepfill"`` (default): the DeepFill v1 style network below. ``"lama"``: the LaMa-style
FFC generator (``ffc.FFCGenerator``); ``"unet"``: a U-Net (``unet.UNetGenerator``). Those two
are single-stage: their "coarse" output is an auxiliary low-resolution head (deep
supervision), their "refined" output the full-resolution logits; they read the same encoded
input, so losses, training, ``Inpainter``, calibration and fusion treat all three alike.

DeepFill v1 style network. Input: train ids (B, H, W) and an inpaint mask (B, H, W), encoded as 22 channels: the one-hot of
the 20 train ids (channel 0 = unknown), the inpaint mask (unknown cells to fill) and "outside
the hull" (unknown cells not to fill), plus with ``InpaintConfig.prior`` the 20 channels of the
nearest-observed prior (``prior``). Output: logits over the 19 train ids 1..19 (logit k is
train id k + 1; 0 is never predicted) for the coarse and the refined stage, at every cell.

Coarse stage: 5x5 conv, two stride-2 downsamplings, dilated 3x3 convs (rates 2, 4, 8, 16), two
nearest-upsampling convs, ELU, no normalisation (the paper's layer list with 19 logits out).
Refinement stage: its input is the coarse softmax composited with the known one-hot (observed
cells keep their class, cells outside the hull stay "unknown"); a dilated branch and a
contextual-attention branch run side by side at 1/4 resolution, are concatenated and decoded.
The attention's hole is the set of feature cells (4 x 4 input cells) whose unobserved share
exceeds ``attn_hole_threshold``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from perception.inpainting.attention import ContextualAttention
from perception.inpainting.blocks import ConvELU, DilatedStack, UpConv
from perception.inpainting.config import NUM_CLASSES, InpaintConfig
from perception.inpainting.ffc import FFCGenerator
from perception.inpainting.prior import prior_channels, write_prior
from perception.inpainting.unet import UNetGenerator
from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN

__all__ = [
    "InpaintNet",
    "InpaintOutput",
    "CoarseNet",
    "RefineNet",
    "Critic",
    "encode_input",
    "encode_input_np",
    "composite",
    "complete",
    "obstacle_probability",
    "OBSTACLE_CHANNELS",
]

OBSTACLE_CHANNELS = torch.from_numpy(np.flatnonzero(OBSTACLE_TRAIN[1:]))
"""Indices into the 19 logits (train id - 1) of the obstacle classes."""


class InpaintOutput(NamedTuple):
    """Logits (B, 19, H, W) of both stages; channel k is train id k + 1."""

    coarse: torch.Tensor
    refined: torch.Tensor


def encode_input(
    classes: torch.Tensor, mask: torch.Tensor, prior: bool = False
) -> torch.Tensor:
    """Train ids (B, H, W) int + inpaint mask (B, H, W) bool -> (B, 22, H, W) float, or
    (B, 42, H, W) with ``prior`` (the 20 channels of ``prior_channels`` appended).

    Mask cells that are observed (class > 0) are treated as observed: they are never filled.
    """
    classes = classes.long()
    known = classes > 0
    hole = mask.bool() & ~known
    outside = ~known & ~hole
    onehot = F.one_hot(classes, NUM_TRAIN).permute(0, 3, 1, 2).float()
    parts = [onehot, hole[:, None].float(), outside[:, None].float()]
    if prior:
        parts.append(prior_channels(classes, hole))
    return torch.cat(parts, dim=1)


def encode_input_np(classes: np.ndarray, mask: np.ndarray, prior: bool = False) -> np.ndarray:
    """``encode_input`` for one map in numpy, for the inference runtimes: train ids (H, W) int +
    inpaint mask (H, W) bool -> (1, 22, H, W) float32, or (1, 42, H, W) with ``prior``.

    Equal to ``encode_input(classes[None], mask[None], prior)`` but built in one zeroed array
    by index writes: at 128 x 128 torch's one-hot, casts and concatenation cost more than the
    ONNX network's own layers do on 2 cores.
    """
    c = np.asarray(classes).astype(np.intp, copy=False)
    if c.ndim != 2 or np.shape(mask) != c.shape:
        raise ValueError(f"classes {c.shape} and mask {np.shape(mask)} must be equal 2-D grids")
    known = c > 0
    hole = np.asarray(mask, bool) & ~known
    h, w = c.shape
    x = np.zeros((1, NUM_TRAIN + 2 + (NUM_TRAIN if prior else 0), h, w), np.float32)
    rows, cols = np.indices((h, w), sparse=True)
    x[0, c, rows, cols] = 1.0
    x[0, NUM_TRAIN][hole] = 1.0
    x[0, NUM_TRAIN + 1][~known & ~hole] = 1.0
    if prior:
        write_prior(c, hole, x[0, NUM_TRAIN + 2 :])
    return x


def composite(x: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
    """Put class probabilities into the hole of an encoded input.

    Args:
        x: (B, C, H, W) from ``encode_input`` (C = 22 or 42). probs: (B, 19, H, W) softmax over
            train ids 1..19.

    Returns: (B, C, H, W): hole cells carry ``probs`` (channel 0 = 0), the rest is unchanged.
    """
    hole = x[:, NUM_TRAIN : NUM_TRAIN + 1]
    filled = torch.cat([torch.zeros_like(probs[:, :1]), probs], dim=1)
    classes = x[:, :NUM_TRAIN] * (1.0 - hole) + filled * hole
    return torch.cat([classes, x[:, NUM_TRAIN:]], dim=1)


def complete(classes: torch.Tensor, mask: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """Completed map (B, H, W) long: observed cells kept, argmax in the hole, 0 outside the hull."""
    classes = classes.long()
    hole = mask.bool() & (classes == 0)
    return torch.where(hole, logits.argmax(dim=1) + 1, classes)


def obstacle_probability(probs: torch.Tensor) -> torch.Tensor:
    """(B, 19, H, W) class probabilities -> (B, H, W) probability of an obstacle class."""
    return probs.index_select(1, OBSTACLE_CHANNELS.to(probs.device)).sum(dim=1)


class CoarseNet(nn.Module):
    """The coarse encoder-decoder.

    Shape: (B, cin, H, W) -> (B, cout, H, W); H, W divisible by 4.
    """

    def __init__(self, cin: int, cout: int, width: int, dilations: tuple[int, ...]) -> None:
        super().__init__()
        c = width
        self.encoder = nn.Sequential(
            ConvELU(cin, c, 5),
            ConvELU(c, 2 * c, 3, stride=2),
            ConvELU(2 * c, 2 * c, 3),
            ConvELU(2 * c, 4 * c, 3, stride=2),
            ConvELU(4 * c, 4 * c, 3),
            ConvELU(4 * c, 4 * c, 3),
        )
        self.dilated = DilatedStack(4 * c, dilations)
        self.decoder = nn.Sequential(
            ConvELU(4 * c, 4 * c, 3),
            ConvELU(4 * c, 4 * c, 3),
            UpConv(4 * c, 2 * c),
            ConvELU(2 * c, 2 * c, 3),
            UpConv(2 * c, c),
            ConvELU(c, c // 2, 3),
            ConvELU(c // 2, cout, 3, act=None),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B, cout, H, W) logits."""
        return self.decoder(self.dilated(self.encoder(x)))


class RefineNet(nn.Module):
    """The refinement network: dilated branch + contextual-attention branch, then a decoder.

    Shape: x (B, cin, H, W), hole (B, 1, H/4, W/4) -> (B, cout, H, W).
    """

    def __init__(self, cin: int, cout: int, config: InpaintConfig) -> None:
        super().__init__()
        c = config.refine
        self.use_attention = config.attention
        self.dilated = nn.Sequential(
            ConvELU(cin, c, 5),
            ConvELU(c, c, 3, stride=2),
            ConvELU(c, 2 * c, 3),
            ConvELU(2 * c, 2 * c, 3, stride=2),
            ConvELU(2 * c, 4 * c, 3),
            ConvELU(4 * c, 4 * c, 3),
            DilatedStack(4 * c, config.dilations),
        )
        self.attn_in = nn.Sequential(
            ConvELU(cin, c, 5),
            ConvELU(c, c, 3, stride=2),
            ConvELU(c, 2 * c, 3),
            ConvELU(2 * c, 4 * c, 3, stride=2),
            ConvELU(4 * c, 4 * c, 3),
            ConvELU(4 * c, 4 * c, 3, act="relu"),
        )
        self.attention = ContextualAttention(
            rate=config.attn_rate,
            patch=config.attn_patch,
            softmax_scale=config.attn_softmax_scale,
            fuse=config.attn_fuse,
            fuse_k=config.attn_fuse_k,
            max_hole=config.attn_source_max_hole,
        )
        self.attn_out = nn.Sequential(ConvELU(4 * c, 4 * c, 3), ConvELU(4 * c, 4 * c, 3))
        self.decoder = nn.Sequential(
            ConvELU(8 * c, 4 * c, 3),
            ConvELU(4 * c, 4 * c, 3),
            UpConv(4 * c, 2 * c),
            ConvELU(2 * c, 2 * c, 3),
            UpConv(2 * c, c),
            ConvELU(c, c // 2, 3),
            ConvELU(c // 2, cout, 3, act=None),
        )

    def forward(self, x: torch.Tensor, hole: torch.Tensor) -> torch.Tensor:
        """x (B, cin, H, W), hole (B, 1, H/4, W/4) nonzero = hole -> (B, cout, H, W) logits."""
        hallu = self.dilated(x)
        p = self.attn_in(x)
        if self.use_attention:
            p = self.attention(p, p, hole)
        p = self.attn_out(p)
        return self.decoder(torch.cat([hallu, p], dim=1))


class InpaintNet(nn.Module):
    """The inpainting network of ``config.arch`` over encoded categorical BEV maps.

    ``"deepfill"``: coarse + refinement network (submodules ``coarse`` and ``refine``, the
    state-dict layout of every earlier checkpoint); ``"lama"`` / ``"unet"``: one generator
    (submodule ``generator``) whose auxiliary head is the "coarse" output.

    Shape: classes (B, H, W) int, mask (B, H, W) bool -> InpaintOutput of (B, 19, H, W) logits;
    H and W divisible by ``config.multiple`` (8 by default).
    """

    def __init__(self, config: InpaintConfig | None = None) -> None:
        super().__init__()
        self.config = config or InpaintConfig()
        cfg = self.config
        cin = cfg.in_channels
        self.generator: nn.Module | None = None
        if cfg.arch == "lama":
            self.generator = FFCGenerator(
                cin, NUM_CLASSES, cfg.width, cfg.downsamples, cfg.blocks, cfg.global_ratio
            )
        elif cfg.arch == "unet":
            self.generator = UNetGenerator(cin, NUM_CLASSES, cfg.width, cfg.levels)
        else:
            self.coarse = CoarseNet(cin, NUM_CLASSES, cfg.width, cfg.dilations)
            self.refine = RefineNet(cin, NUM_CLASSES, cfg)

    def attention_hole(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) encoded input -> (B, 1, H/4, W/4) bool hole for the attention."""
        unobserved = x[:, :1]
        return F.avg_pool2d(unobserved, 4) > self.config.attn_hole_threshold

    def forward_encoded(self, x: torch.Tensor) -> InpaintOutput:
        """(B, C, H, W) encoded input (``config.in_channels``) -> InpaintOutput (coarse,
        refined) (B, 19, H, W)."""
        h, w = x.shape[-2:]
        m = self.config.multiple
        if h % m or w % m:
            raise ValueError(f"grid {h}x{w}: rows and cols must be divisible by {m}")
        if self.generator is not None:
            aux, logits = self.generator(x)
            return InpaintOutput(aux, logits)
        coarse = self.coarse(x)
        x2 = composite(x, torch.softmax(coarse, dim=1))
        refined = self.refine(x2, self.attention_hole(x))
        return InpaintOutput(coarse, refined)

    def forward(self, classes: torch.Tensor, mask: torch.Tensor) -> InpaintOutput:
        """classes (B, H, W) int, mask (B, H, W) bool -> InpaintOutput (B, 19, H, W) each."""
        return self.forward_encoded(encode_input(classes, mask, self.config.prior))


class Critic(nn.Module):
    """WGAN-GP critic (the paper's global and local critics): four 5x5 stride-2 convs with
    leaky ReLU, widths (w, 2w, 4w, 4w), then a mean over the grid and a linear score.

    Shape: (B, cin, H, W) -> (B,) scores; H, W divisible by 16.
    """

    def __init__(self, cin: int, width: int = 64) -> None:
        super().__init__()
        widths = (width, 2 * width, 4 * width, 4 * width)
        layers: list[nn.Module] = []
        c = cin
        for w in widths:
            layers += [nn.Conv2d(c, w, 5, stride=2, padding=2), nn.LeakyReLU(0.2)]
            c = w
        self.features = nn.Sequential(*layers)
        self.score = nn.Linear(c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, cin, H, W) -> (B,)."""
        return self.score(self.features(x).mean(dim=(2, 3))).squeeze(1)
