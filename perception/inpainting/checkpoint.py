"""Reading and writing inpainting weights: plain-type dictionaries, ``weights_only`` loading.

An export (``inpaint.pt``, what ships) holds::

    {"format": "imagine-inpaint", "format_version": 1, "config": InpaintConfig.to_dict(),
     "meta": {...plain types: pool_factor, input_resolution_m, name, ...},
     "model": state_dict}

Every failure names the file and, for a state dict that does not fit, the first missing,
unexpected or mis-shaped key: reading and checking are ``perception.checkpoint``'s, shared with
the segmentation and stereo loaders; only the export format and ``widen_inputs`` are here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from perception.checkpoint import (
    extract_state_dict,
    load_state_dict_checked,
    read_checkpoint,
    torch_save_atomic,
)
from perception.inpainting.config import InpaintConfig

__all__ = ["EXPORT_FORMAT", "save_export", "load_export", "widen_inputs"]

EXPORT_FORMAT = "imagine-inpaint"
EXPORT_VERSION = 1


def save_export(
    path: str | Path, model: nn.Module, config: InpaintConfig, meta: dict[str, Any]
) -> None:
    """Write the small shipping file: weights, config and plain-type metadata."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    torch_save_atomic(
        {
            "format": EXPORT_FORMAT,
            "format_version": EXPORT_VERSION,
            "config": config.to_dict(),
            "meta": dict(meta),
            "model": state,
        },
        path,
    )


def load_export(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, InpaintConfig, dict[str, Any]]:
    """Read an export (or a training checkpoint) -> (InpaintNet with weights, config, meta)."""
    from perception.inpainting.model import InpaintNet

    obj = read_checkpoint(path, map_location)
    for key in ("config", "model"):
        if key not in obj:
            raise ValueError(f"{path}: not an inpainting checkpoint (no {key!r} entry)")
    fmt = obj.get("format", "")
    if not str(fmt).startswith(EXPORT_FORMAT):
        raise ValueError(f"{path}: unknown checkpoint format {fmt!r}")
    try:
        config = InpaintConfig.from_dict(obj["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad config: {exc}") from exc
    model = InpaintNet(config)
    load_state_dict_checked(model, extract_state_dict(obj, path, keys=("model",)), path)
    meta = obj.get("meta", {})
    return model, config, dict(meta) if isinstance(meta, dict) else {}


def widen_inputs(
    src: dict[str, torch.Tensor], ref: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Fit ``src`` weights to the state dict ``ref`` of a model that reads more input channels.

    Equal shapes are copied; a conv weight (out, in, kh, kw) whose ``in`` grew gets its old
    weights in the leading input channels and zeros in the new ones, so the widened network
    computes exactly what the old one did until training teaches it to use the new channels.
    Any other difference is a ``ValueError`` naming the key.
    """
    out: dict[str, torch.Tensor] = {}
    for key, r in ref.items():
        if key not in src:
            raise ValueError(f"initial weights have no key {key!r}")
        s = src[key]
        if s.shape == r.shape:
            out[key] = s.clone()
        elif (
            s.ndim == 4 and r.ndim == 4 and s.shape[0] == r.shape[0]
            and s.shape[2:] == r.shape[2:] and s.shape[1] < r.shape[1]
        ):  # fmt: skip
            w = torch.zeros_like(r)
            w[:, : s.shape[1]] = s
            out[key] = w
        else:
            raise ValueError(
                f"initial weights: key {key!r} has shape {tuple(s.shape)}, the model expects "
                f"{tuple(r.shape)}"
            )
    return out
