"""Configuration of the inpainting network (a frozen dataclass stored in checkpoints)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from perception.inpainting.resample import POOL_RULES, PoolRule
from perception.labels import NUM_TRAIN

__all__ = ["InpaintConfig", "NUM_CLASSES", "IN_CHANNELS", "ARCHS", "Arch", "ARCH_NAMES"]

NUM_CLASSES = NUM_TRAIN - 1
"""Predicted classes: train ids 1..19 (logit k is train id k + 1); 0 is never predicted."""

IN_CHANNELS = NUM_TRAIN + 2
"""Input channels: one-hot of the 20 train ids (channel 0 = unknown), inpaint mask, outside hull."""

Arch = Literal["deepfill", "lama", "unet"]
ARCHS: tuple[Arch, ...] = ("deepfill", "lama", "unet")
"""Network architectures: the DeepFill v1 style two-stage net (``model``), the LaMa-style FFC
generator (``ffc``), the U-Net (``unet``)."""

ARCH_NAMES: dict[str, str] = {
    "deepfill": "deepfill-v1-semantic",
    "lama": "lama-ffc-semantic",
    "unet": "unet-semantic",
}
"""The model name a run of each architecture writes into its weights' meta."""


@dataclass(frozen=True)
class InpaintConfig:
    """Architecture and sizes of the inpainting network.

    ``arch`` picks the network (``ARCHS``; default ``"deepfill"``, the original network:
    checkpoints written before the field existed do not store it and load as before). Shared by all:
    ``width`` (base width), ``pool``, ``prior``. ``"lama"`` (``ffc.FFCGenerator``):
    ``downsamples`` stride-2 steps to the bottleneck, ``blocks`` FFC residual blocks there,
    ``global_ratio`` of the bottleneck channels in the spectral branch. ``"unet"``
    (``unet.UNetGenerator``): ``levels`` resolutions. The remaining fields size the DeepFill
    network and are ignored by the other two:

    ``width`` is the paper's base width (cnum = 32); ``refine_width`` sizes both refinement
    branches and their decoder (None: same as ``width``). The contextual attention matches
    ``attn_patch`` x ``attn_patch`` patches at 1/``attn_rate`` of the feature resolution
    (the feature maps are 1/4 of the input), with softmax scale ``attn_softmax_scale`` and the
    paper's score fusion (``attn_fuse``, kernel ``attn_fuse_k``). A feature cell (4 x 4 input
    cells) counts as hole for the attention when more than ``attn_hole_threshold`` of its input
    cells are unobserved (in the mask or outside the hull; default 0.9: at most one of the 16
    cells observed): sparse lidar maps have almost no fully observed 4 x 4 block, so the
    paper's "any hole pixel" rule at the input resolution would leave no sources. A source
    patch may read at most ``attn_source_max_hole`` hole feature cells (share; default 0 = none,
    the paper's rule, so hole features never reach the fill). ``prior`` adds the
    nearest-observed-label channels of ``perception.inpainting.prior`` to the input (our
    addition; off = the paper's input).
    """

    arch: Arch = "deepfill"
    width: int = 32
    refine_width: int | None = None
    dilations: tuple[int, ...] = (2, 4, 8, 16)
    attention: bool = True
    attn_rate: int = 2
    attn_patch: int = 3
    attn_softmax_scale: float = 10.0
    attn_fuse: bool = True
    attn_fuse_k: int = 3
    attn_hole_threshold: float = 0.9
    attn_source_max_hole: float = 0.0
    pool: PoolRule = "majority"  # map -> working grid class pooling: majority | obstacle (resample)
    prior: bool = False  # also read the nearest-observed prior channels (``prior``)
    downsamples: int = 2  # lama: stride-2 steps to the bottleneck (1/4 of the grid)
    blocks: int = 6  # lama: FFC residual blocks
    global_ratio: float = 0.75  # lama: share of bottleneck channels in the spectral branch
    levels: int = 5  # unet: resolutions (the bottleneck is 1/2**(levels-1) of the grid)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"InpaintConfig.arch must be one of {ARCHS}, got {self.arch!r}")
        if not 1 <= self.downsamples <= 4:
            raise ValueError(f"InpaintConfig.downsamples must be 1..4, got {self.downsamples}")
        if self.blocks < 1:
            raise ValueError(f"InpaintConfig.blocks must be >= 1, got {self.blocks}")
        if not 0.0 < self.global_ratio < 1.0:
            raise ValueError(
                f"InpaintConfig.global_ratio must be in (0, 1), got {self.global_ratio}"
            )
        if not 2 <= self.levels <= 6:
            raise ValueError(f"InpaintConfig.levels must be 2..6, got {self.levels}")
        if self.pool not in POOL_RULES:
            raise ValueError(f"InpaintConfig.pool must be one of {POOL_RULES}, got {self.pool!r}")
        if self.width < 2 or self.width % 2:
            raise ValueError(f"InpaintConfig.width must be an even number >= 2, got {self.width}")
        if self.refine_width is not None and (self.refine_width < 2 or self.refine_width % 2):
            raise ValueError(
                f"InpaintConfig.refine_width must be None or an even number >= 2, "
                f"got {self.refine_width}"
            )
        if self.attn_rate not in (1, 2, 4):
            raise ValueError(f"InpaintConfig.attn_rate must be 1, 2 or 4, got {self.attn_rate}")
        if self.attn_patch < 1 or self.attn_patch % 2 == 0:
            raise ValueError(f"InpaintConfig.attn_patch must be odd, got {self.attn_patch}")
        if self.attn_fuse_k < 1 or self.attn_fuse_k % 2 == 0:
            raise ValueError(f"InpaintConfig.attn_fuse_k must be odd, got {self.attn_fuse_k}")
        if not 0.0 <= self.attn_hole_threshold < 1.0:
            raise ValueError(
                "InpaintConfig.attn_hole_threshold must be in [0, 1), "
                f"got {self.attn_hole_threshold}"
            )
        if not 0.0 <= self.attn_source_max_hole < 1.0:
            raise ValueError(
                "InpaintConfig.attn_source_max_hole must be in [0, 1), "
                f"got {self.attn_source_max_hole}"
            )
        if any(int(d) < 1 for d in self.dilations):
            raise ValueError(f"InpaintConfig.dilations must be >= 1, got {self.dilations}")
        object.__setattr__(self, "dilations", tuple(int(d) for d in self.dilations))

    @property
    def refine(self) -> int:
        """Base width of the refinement network."""
        return self.width if self.refine_width is None else self.refine_width

    @property
    def in_channels(self) -> int:
        """Input channels: ``IN_CHANNELS``, plus the 20 prior channels with ``prior``."""
        return IN_CHANNELS + (NUM_TRAIN if self.prior else 0)

    @property
    def multiple(self) -> int:
        """Grid sizes (rows and cols) must be divisible by this (8 at least, for all)."""
        if self.arch == "lama":
            return max(8, 2**self.downsamples)
        if self.arch == "unet":
            return max(8, 2 ** (self.levels - 1))
        return max(8, 4 * self.attn_rate)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (checkpoints load with ``weights_only=True``)."""
        d = asdict(self)
        d["dilations"] = list(self.dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> InpaintConfig:
        """Inverse of ``to_dict``; an unknown field is a ``ValueError`` naming it."""
        known = {f.name for f in fields(cls)}
        for key in d:
            if key not in known:
                raise ValueError(f"unknown InpaintConfig field {key!r}")
        d = dict(d)
        if "dilations" in d:
            d["dilations"] = tuple(d["dilations"])
        return cls(**d)
