"""Checkpoint files: weights-only loading, key-by-key checks, atomic saving.

Every model loader (segmentation, stereo, inpainting) goes through here so that a wrong file
fails the same way: a ``ValueError`` naming the file and the first key that does not fit
(missing, unexpected, or of another shape). A model is never left with random weights silently.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from perception.atomic import atomic_path

__all__ = [
    "load_checkpoint",
    "read_checkpoint",
    "extract_state_dict",
    "check_state_dict",
    "load_state_dict_checked",
    "torch_save_atomic",
]

# Buffers a checkpoint may lack without harm: torch < 0.4.1 BatchNorm had no batch counter, and
# it only matters for momentum=None training, never in eval mode.
OPTIONAL_SUFFIXES: tuple[str, ...] = ("num_batches_tracked",)


def _reason(err: BaseException) -> str:
    """The informative line of a torch.load error (its first lines are generic advice)."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    for ln in lines:
        if "WeightsUnpickler error" in ln or "Unsupported global" in ln:
            return ln[:300]
    return (lines[-1] if lines else type(err).__name__)[:300]


def load_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    safe_globals: Iterable[Any] = (),
) -> Any:
    """``torch.load(path, weights_only=True)`` with only ``safe_globals`` allowed beyond torch's.

    ``map_location`` defaults to the CPU because released files often hold CUDA tensors.
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (naming the file) for one
    that is not a weights-only checkpoint (corrupt, or pickling arbitrary objects).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: checkpoint file not found")
    try:
        with torch.serialization.safe_globals(list(safe_globals)):
            return torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # corrupt files fail in many ways (pickle, struct, zip, EOF)
        raise ValueError(f"{p}: not a readable weights-only checkpoint: {_reason(e)}") from None


def read_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    safe_globals: Iterable[Any] = (),
) -> dict[str, Any]:
    """``load_checkpoint`` of a file whose top level must be a dict (this project's own
    training and export files); anything else is a ``ValueError`` naming the file."""
    obj = load_checkpoint(path, map_location, safe_globals)
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: checkpoint is a {type(obj).__name__}, expected a dict")
    return obj


def extract_state_dict(
    obj: Any, source: str | Path, keys: Iterable[str] = ("state_dict",)
) -> dict[str, torch.Tensor]:
    """The tensor dict inside a checkpoint: under the first of ``keys`` present, or ``obj``
    itself if it already is one. A DataParallel ``module.`` prefix is removed."""
    keys = tuple(keys)
    if not isinstance(obj, Mapping):
        raise ValueError(f"{source}: checkpoint is a {type(obj).__name__}, expected a dict")
    for k in keys:
        if k in obj:
            obj = obj[k]
            break
    else:
        if not all(isinstance(v, torch.Tensor) for v in obj.values()):
            raise ValueError(
                f"{source}: no {' / '.join(repr(k) for k in keys)} entry in the checkpoint "
                f"(top-level keys: {', '.join(map(str, list(obj)[:8]))})"
            )
    if not isinstance(obj, Mapping) or not obj:
        raise ValueError(f"{source}: the state dict is empty or not a dict")
    for k, v in obj.items():
        if not isinstance(v, torch.Tensor):
            raise ValueError(f"{source}: state-dict entry {k!r} is a {type(v).__name__}, "
                             "not a tensor")
    state = dict(obj)
    if all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def check_state_dict(
    model: nn.Module,
    state: Mapping[str, torch.Tensor],
    source: str | Path,
    optional_suffixes: tuple[str, ...] = OPTIONAL_SUFFIXES,
) -> None:
    """Raise ``ValueError`` naming ``source`` and the first key that does not fit ``model``."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state and not k.endswith(optional_suffixes)]
    unexpected = [k for k in state if k not in expected]
    # Walk the model's keys in order so the message names the first layer that does not fit.
    for k, want in expected.items():
        if k not in state:
            if k.endswith(optional_suffixes):
                continue
            raise ValueError(
                f"{source}: missing key {k!r} ({len(missing)} missing, {len(unexpected)} "
                "unexpected in all; wrong file or backbone?)"
            )
        if tuple(state[k].shape) != tuple(want.shape):
            raise ValueError(
                f"{source}: key {k!r} has shape {tuple(state[k].shape)}, the model expects "
                f"{tuple(want.shape)} (wrong class count or architecture?)"
            )
    if unexpected:
        raise ValueError(
            f"{source}: unexpected key {unexpected[0]!r} ({len(unexpected)} unexpected in all; "
            "wrong file or backbone?)"
        )


def load_state_dict_checked(
    model: nn.Module, state: Mapping[str, torch.Tensor], source: str | Path
) -> nn.Module:
    """Check ``state`` against ``model`` (see ``check_state_dict``), then copy it in."""
    check_state_dict(model, state, source)
    result = model.load_state_dict(dict(state), strict=False)
    leftover = [k for k in result.missing_keys if not k.endswith(OPTIONAL_SUFFIXES)]
    if leftover or result.unexpected_keys:  # cannot happen after the check; kept as a guard
        raise ValueError(f"{source}: state dict does not fit the model ({leftover[:1]})")
    return model


def torch_save_atomic(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temp file beside ``path``, then rename (no half-written file)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
