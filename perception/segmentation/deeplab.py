"""DeepLabv3+ (Chen et al. 2018) with MobileNetV2 or ResNet-101, loadable unchanged from the
public VainF/DeepLabV3Plus-Pytorch Cityscapes checkpoints.

Those files (``best_deeplabv3plus_{mobilenet,resnet101}_cityscapes_os16.pth``) are dicts with
``model_state`` (keys ``backbone.*`` and ``classifier.*``, no ``module.`` prefix),
``optimizer_state``, ``scheduler_state``, ``cur_itrs`` and ``best_score`` (a numpy float64, so
``weights_only`` loading allows exactly numpy's scalar reconstructor, ``numpy.dtype`` and the
float64 dtype class, nothing else). They were trained at output stride 16, 19 Cityscapes
train ids, ImageNet-normalised RGB in [0, 1]; logits are upsampled bilinearly
(``align_corners=False``) to the input size. The output stride has no weights of its own, so a
wrong one loads silently and degrades the output: it is an explicit argument.

Class ids are whatever the checkpoint predicts: Cityscapes train ids for the public files
(map them with ``perception.labels.cityscapes_to_train``), SemanticKITTI train ids for this
project's own model (``num_classes=20``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.checkpoint import extract_state_dict, load_checkpoint, load_state_dict_checked
from perception.normalize import imagenet_tensor
from perception.segmentation import mobilenetv2, resnet
from perception.segmentation.aspp import DeepLabV3PlusHead, aspp_rates

__all__ = [
    "DeepLabV3Plus",
    "build_deeplabv3plus",
    "load_deeplabv3plus",
    "segment",
    "normalise_image",
    "CHECKPOINT_SAFE_GLOBALS",
    "BACKBONES",
]

Backbone = Literal["mobilenet", "resnet101"]
BACKBONES: tuple[str, ...] = ("mobilenet", "resnet101")

# ``best_score`` is ``np.float64``: pickled as numpy's scalar reconstructor applied to a dtype.
# numpy 1.x wrote the reconstructor as ``numpy.core.multiarray.scalar``, numpy 2 as
# ``numpy._core.multiarray.scalar``; both names map to the same function.
_np_scalar = np._core.multiarray.scalar  # type: ignore[attr-defined]
CHECKPOINT_SAFE_GLOBALS: tuple = (
    _np_scalar,
    (_np_scalar, "numpy.core.multiarray.scalar"),
    np.dtype,
    type(np.dtype(np.float64)),  # numpy.dtypes.Float64DType (numpy >= 1.25)
)


class DeepLabV3Plus(nn.Module):
    """(N,3,H,W) ImageNet-normalised RGB -> (N, num_classes, H, W) logits."""

    def __init__(self, backbone: nn.Module, head: DeepLabV3PlusHead, backbone_name: str,
                 num_classes: int, output_stride: int) -> None:
        super().__init__()
        self.backbone = backbone
        self.classifier = head
        self.backbone_name = backbone_name
        self.num_classes = num_classes
        self.output_stride = output_stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low, high = self.backbone(x)
        logits = self.classifier(low, high)
        return F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)


def build_deeplabv3plus(backbone: Backbone = "mobilenet", num_classes: int = 19,
                        output_stride: int = 16) -> DeepLabV3Plus:
    """A randomly initialised DeepLabv3+ (train mode), for training or for loading weights."""
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    rates = aspp_rates(output_stride)
    if backbone == "mobilenet":
        net: nn.Module = mobilenetv2.MobileNetV2Backbone(output_stride)
        high, low = mobilenetv2.HIGH_LEVEL_CHANNELS, mobilenetv2.LOW_LEVEL_CHANNELS
    elif backbone == "resnet101":
        net = resnet.resnet101_backbone(output_stride)
        high, low = resnet.HIGH_LEVEL_CHANNELS, resnet.LOW_LEVEL_CHANNELS
    else:
        raise ValueError(f"backbone must be one of {', '.join(BACKBONES)}, got {backbone!r}")
    head = DeepLabV3PlusHead(high, low, num_classes, rates)
    return DeepLabV3Plus(net, head, backbone, num_classes, output_stride)


def load_deeplabv3plus(
    path: str | Path,
    backbone: Backbone = "mobilenet",
    num_classes: int = 19,
    output_stride: int = 16,
    device: str | torch.device = "cpu",
) -> DeepLabV3Plus:
    """A DeepLabv3+ checkpoint -> model in eval mode on ``device``.

    Accepts the VainF training checkpoint (``model_state`` + optimiser state etc.), a dict with
    ``state_dict``, or a bare state dict (a DataParallel ``module.`` prefix is dropped).
    Raises ``FileNotFoundError`` / ``ValueError`` naming the file and the first bad key (a
    wrong backbone shows as a missing key, a wrong class count as a shape mismatch).
    """
    device = torch.device(device)
    model = build_deeplabv3plus(backbone, num_classes, output_stride)
    obj = load_checkpoint(path, map_location=device, safe_globals=CHECKPOINT_SAFE_GLOBALS)
    state = extract_state_dict(obj, path, keys=("model_state", "state_dict"))
    load_state_dict_checked(model, state, path)
    return model.to(device).eval()


def normalise_image(rgb: np.ndarray) -> torch.Tensor:
    """(H,W,3) uint8 RGB -> (1,3,H,W) float32, [0,1] then ImageNet mean/std."""
    return imagenet_tensor(rgb, "image")[None]


def segment(model: DeepLabV3Plus, rgb: np.ndarray) -> np.ndarray:
    """Per-pixel class ids (H, W) int64 (argmax of the logits) for an (H,W,3) uint8 image."""
    x = normalise_image(rgb)
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            logits = model(x.to(dev))
    finally:
        model.train(was_training)
    return logits[0].argmax(dim=0).cpu().numpy().astype(np.int64)
