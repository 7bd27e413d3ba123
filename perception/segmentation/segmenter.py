"""``Segmenter``: a loaded DeepLabv3+ as one function, RGB image -> SemanticKITTI train ids.

Callers (the stereo pipeline, the service, the evaluation) see only ``seg(rgb) -> (H, W) uint8
train ids``, whatever the model behind it predicts:

* this project's models (``num_classes=20``) predict train ids directly, 0 = sky / nothing to
  map (``imagine train-seg`` learns 0 as a class);
* the public Cityscapes models (19 classes) are mapped with ``cityscapes_to_train`` (sky -> 0).

Which one a file holds is read from the shape of its last layer (19 or 20 outputs), the
backbone from its key names (``backbone.low_level_features`` = MobileNetV2, ``backbone.conv1``
= ResNet-101), so ``Segmenter.load(path)`` needs no flags for either kind.

A model trained on downscaled images runs at that scale: ``input_scale`` (e.g. 0.5) shrinks
the image (area filter) before the network and brings the logits back to full size (bilinear)
before the argmax. The shipped ``weights/segmenter.pt`` (``export_segmenter``) stores it,
with the architecture, under ``segmenter``; its weights are float16 (half the file size; they
are cast back to float32 on load) under ``model_state``, so ``load_deeplabv3plus(path,
num_classes=20)`` reads the file too.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from perception.atomic import atomic_path
from perception.checkpoint import extract_state_dict, load_checkpoint, load_state_dict_checked
from perception.labels import NUM_TRAIN, cityscapes_to_train
from perception.segmentation.deeplab import (
    BACKBONES,
    CHECKPOINT_SAFE_GLOBALS,
    DeepLabV3Plus,
    build_deeplabv3plus,
    normalise_image,
)
from perception.weights_dir import WEIGHTS_DIR_ENV, weights_file

__all__ = [
    "SegmenterLike",
    "Segmenter",
    "LabelSpace",
    "default_segmenter_weights",
    "default_segmenter",
    "export_segmenter",
    "detect_architecture",
]



def default_segmenter_weights() -> Path:
    """The shipped ``segmenter.pt``: in ``$IMAGINE_WEIGHTS_DIR`` when set, else ``weights/`` at
    the repository root (``perception.weights_dir``), resolved at each call."""
    return weights_file("segmenter.pt")


def __getattr__(name: str) -> Path:
    # ``DEFAULT_SEGMENTER_WEIGHTS`` stays importable, computed on access so that it follows
    # IMAGINE_WEIGHTS_DIR instead of freezing the source tree's path at import time.
    if name == "DEFAULT_SEGMENTER_WEIGHTS":
        return default_segmenter_weights()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


LabelSpace = Literal["semantic_kitti", "cityscapes"]
_CLASSES_OF: dict[str, int] = {"semantic_kitti": NUM_TRAIN, "cityscapes": 19}
_LAST_LAYER = "classifier.classifier.3.weight"
_FORMAT = 1


class SegmenterLike(Protocol):
    """Anything that labels an image: ``(H, W, 3) uint8 RGB -> (H, W) uint8 train ids``."""

    def __call__(self, rgb: np.ndarray) -> np.ndarray: ...


def detect_architecture(state: Mapping[str, torch.Tensor], source: str | Path
                        ) -> tuple[str, LabelSpace]:
    """(backbone, label space) of a DeepLabv3+ state dict, from its key names and class count."""
    if any(k.startswith("backbone.low_level_features.") for k in state):
        backbone = "mobilenet"
    elif "backbone.conv1.weight" in state:
        backbone = "resnet101"
    else:
        raise ValueError(f"{source}: not a DeepLabv3+ MobileNetV2/ResNet-101 state dict "
                         f"(first key {next(iter(state), None)!r})")
    if _LAST_LAYER not in state:
        raise ValueError(f"{source}: missing key {_LAST_LAYER!r} (not a DeepLabv3+ checkpoint?)")
    n = int(state[_LAST_LAYER].shape[0])
    for space, count in _CLASSES_OF.items():
        if n == count:
            return backbone, space  # type: ignore[return-value]
    raise ValueError(f"{source}: key {_LAST_LAYER!r} has {n} classes; expected 20 (SemanticKITTI "
                     "train ids) or 19 (Cityscapes)")


class Segmenter:
    """A DeepLabv3+ in eval mode that returns SemanticKITTI train ids (module docstring)."""

    def __init__(self, model: DeepLabV3Plus, label_space: LabelSpace = "semantic_kitti",
                 input_scale: float = 1.0, name: str = "deeplabv3plus") -> None:
        if label_space not in _CLASSES_OF:
            raise ValueError(f"label_space must be one of {', '.join(_CLASSES_OF)}, "
                             f"got {label_space!r}")
        if model.num_classes != _CLASSES_OF[label_space]:
            raise ValueError(f"a {label_space} segmenter needs {_CLASSES_OF[label_space]} "
                             f"classes, the model has {model.num_classes}")
        if not 0 < input_scale <= 1:
            raise ValueError(f"input_scale must be in (0, 1], got {input_scale}")
        self.model = model.eval()
        self.label_space: LabelSpace = label_space
        self.input_scale = float(input_scale)
        self.name = name

    def __repr__(self) -> str:
        return (f"Segmenter({self.name!r}, {self.model.backbone_name}, {self.label_space}, "
                f"input_scale={self.input_scale:g})")

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def logits(self, rgb: np.ndarray) -> torch.Tensor:
        """(C, H, W) float32 logits at the image's full size for an (H, W, 3) uint8 RGB image."""
        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise ValueError(f"image must be an (H, W, 3) uint8 RGB array, got {a.dtype} "
                             f"{a.shape}")
        h, w = a.shape[:2]
        if self.input_scale != 1.0:
            size = (max(1, round(w * self.input_scale)), max(1, round(h * self.input_scale)))
            a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
        with torch.inference_mode():
            out = self.model(normalise_image(a).to(self.device))
            if out.shape[-2:] != (h, w):
                out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
        return out[0]

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) uint8 SemanticKITTI train ids (0 = nothing to map)."""
        # max().indices is the argmax; on CPU it is ~3x faster than argmax over the channel
        # axis of a (C, H, W) tensor (80 vs 25 ms at 1242 x 375 x 20).
        ids = self.logits(rgb).max(dim=0).indices.cpu().numpy()
        if self.label_space == "cityscapes":
            return cityscapes_to_train(ids)
        return ids.astype(np.uint8)

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        input_scale: float | None = None,
        output_stride: int | None = None,
        device: str | torch.device = "cpu",
    ) -> Segmenter:
        """Any DeepLabv3+ checkpoint this project reads (``load_deeplabv3plus``'s formats, or an
        ``export_segmenter`` file) -> ``Segmenter``. Backbone and label space come from the
        weights; ``input_scale`` and ``output_stride`` from the file's ``segmenter`` entry
        when it has one, else 1.0 and 16, unless given here. Raises ``FileNotFoundError`` /
        ``ValueError`` naming the file (and the first bad key)."""
        path = Path(path)
        device = torch.device(device)
        obj = load_checkpoint(path, map_location=device, safe_globals=CHECKPOINT_SAFE_GLOBALS)
        meta = obj.get("segmenter", {}) if isinstance(obj, Mapping) else {}
        if not isinstance(meta, Mapping):
            raise ValueError(f"{path}: entry 'segmenter' is a {type(meta).__name__}, not a dict")
        state = extract_state_dict(obj, path, keys=("model_state", "state_dict"))
        backbone, space = detect_architecture(state, path)
        if meta.get("backbone", backbone) != backbone or meta.get("label_space", space) != space:
            raise ValueError(f"{path}: its 'segmenter' entry says {meta.get('backbone')}/"
                             f"{meta.get('label_space')}, the weights are {backbone}/{space}")
        stride = int(output_stride or meta.get("output_stride", 16))
        model = build_deeplabv3plus(backbone, _CLASSES_OF[space], stride)  # type: ignore[arg-type]
        load_state_dict_checked(model, state, path)
        scale = float(input_scale if input_scale is not None else meta.get("input_scale", 1.0))
        return cls(model.to(device), space, scale, name=str(meta.get("name", path.stem)))

    @classmethod
    def default(cls, device: str | torch.device = "cpu") -> Segmenter:
        """The shipped ``segmenter.pt`` (``default_segmenter_weights()``; see
        ``weights/SEGMENTER_CARD.md``)."""
        path = default_segmenter_weights()
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: shipped segmentation weights not found (set {WEIGHTS_DIR_ENV} to the "
                "folder holding segmenter.pt, or train with `imagine train-seg` and copy "
                "RUN/segmenter.pt there, or pass a checkpoint / per-pixel labels explicitly)")
        return cls.load(path, device=device)


@lru_cache(maxsize=2)
def _default_cached(device: str, path: Path) -> Segmenter:
    # Keyed by the path too: a changed IMAGINE_WEIGHTS_DIR must not return the old model.
    return Segmenter.default(device)


def default_segmenter(device: str = "cpu") -> Segmenter:
    """The shipped segmenter, loaded once per process and device (``Segmenter.default``).
    Raises ``FileNotFoundError`` naming ``weights/segmenter.pt`` when it is missing."""
    return _default_cached(str(device), default_segmenter_weights())


def export_segmenter(
    checkpoint: str | Path,
    out: str | Path,
    *,
    input_scale: float = 1.0,
    name: str = "deeplabv3plus",
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """A training checkpoint (``OUT/latest.pth``) -> a small inference file at ``out``:
    ``model_state`` (float16 weights, integer buffers unchanged) and ``segmenter`` (backbone,
    num_classes, label_space, output_stride, input_scale, name, format, and ``extra`` entries
    of plain values). Written atomically; returns ``out``."""
    checkpoint, out = Path(checkpoint), Path(out)
    obj = load_checkpoint(checkpoint, safe_globals=CHECKPOINT_SAFE_GLOBALS)
    state = extract_state_dict(obj, checkpoint, keys=("model_state", "state_dict"))
    backbone, space = detect_architecture(state, checkpoint)
    assert backbone in BACKBONES
    stride = int(obj.get("train_config", {}).get("output_stride", 16)) if isinstance(
        obj, Mapping) else 16
    half = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in state.items()}
    meta: dict[str, Any] = {
        "format": _FORMAT, "name": name, "backbone": backbone, "label_space": space,
        "num_classes": _CLASSES_OF[space], "output_stride": stride,
        "input_scale": float(input_scale),
    }
    meta.update(dict(extra or {}))
    with atomic_path(out) as tmp:
        torch.save({"model_state": half, "segmenter": meta}, tmp)
    return out
