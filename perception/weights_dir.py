"""Where the shipped weights are looked for: ``IMAGINE_WEIGHTS_DIR``, else the source tree's
``weights/``, else the installed data package ``imagine_weights``.

The default checkpoints (``inpaint.pt``, with its ``inpaint.calibration.json`` when it has one,
and ``segmenter.pt``) live beside the sources in ``weights/`` (a source checkout or an editable
install). A wheel (``pip install .``) carries the same files as the data-only package
``imagine_weights`` (see setup.py), found by the import system. A container with the
weights on a volume, or a test that wants other weights, points ``IMAGINE_WEIGHTS_DIR`` at a
folder holding those files. The variable is read on every call (never cached at import), so a
process that sets it after importing the project still gets it.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

__all__ = [
    "WEIGHTS_DIR_ENV",
    "SOURCE_WEIGHTS_DIR",
    "WEIGHTS_PACKAGE",
    "installed_weights_dir",
    "weights_dir",
    "weights_file",
]

WEIGHTS_DIR_ENV = "IMAGINE_WEIGHTS_DIR"
"""Environment variable: a folder that replaces the source tree's ``weights/``."""

SOURCE_WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
"""``weights/`` at the repository root."""

WEIGHTS_PACKAGE = "imagine_weights"
"""The data-only package a wheel installs the shipped weights as."""


def installed_weights_dir() -> Path | None:
    """The folder of the installed ``imagine_weights`` package, or None when it is absent."""
    # A data-only (namespace) package: its search locations are the folders themselves.
    spec = importlib.util.find_spec(WEIGHTS_PACKAGE)
    if spec is None or spec.submodule_search_locations is None:
        return None
    folders = [Path(p) for p in spec.submodule_search_locations if Path(p).is_dir()]
    return folders[0] if folders else None


def weights_dir() -> Path:
    """``$IMAGINE_WEIGHTS_DIR`` when set and not empty, else ``SOURCE_WEIGHTS_DIR`` when it
    exists, else the installed ``imagine_weights`` package (else ``SOURCE_WEIGHTS_DIR``, so a
    missing file is reported where a source checkout keeps it)."""
    value = os.environ.get(WEIGHTS_DIR_ENV, "").strip()
    if value:
        return Path(value).expanduser()
    if SOURCE_WEIGHTS_DIR.is_dir():
        return SOURCE_WEIGHTS_DIR
    return installed_weights_dir() or SOURCE_WEIGHTS_DIR


def weights_file(name: str) -> Path:
    """``name`` (e.g. ``"inpaint.pt"``) in ``weights_dir()``; whether it exists is the
    caller's business (each says what to do when it is missing)."""
    return weights_dir() / name
