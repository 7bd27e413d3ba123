"""ImageNet input normalisation, shared by the segmentation and stereo networks.

Both the DeepLabv3+ and the PSMNet checkpoints were trained on RGB in [0, 1] normalised by the
ImageNet channel mean and standard deviation. Importing this module does not import torch
(only calling ``imagenet_tensor`` does).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "imagenet_tensor"]

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


def imagenet_tensor(rgb: np.ndarray, name: str = "image") -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32: [0, 1], then ImageNet mean / std.

    Raises ``ValueError`` naming ``name`` for anything but an (H, W, 3) uint8 array.
    """
    import torch

    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} must be an (H, W, 3) uint8 RGB image, got {a.dtype} {a.shape}")
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (t - mean) / std
