"""Where the shipped weights are looked for: ``IMAGINE_WEIGHTS_DIR`` or the source tree's
``weights/``.

The default checkpoints (``inpaint.pt`` with its ``inpaint.calibration.json``, and
``segmenter.pt``) live beside the sources in ``weights/``, which only exists in a source
checkout or an editable install. A wheel install, a container with the weights on a volume, or
a test that wants other weights points ``IMAGINE_WEIGHTS_DIR`` at a folder holding those files.
The variable is read on every call (never cached at import), so a process that sets it after
importing the project still gets it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["WEIGHTS_DIR_ENV", "SOURCE_WEIGHTS_DIR", "weights_dir", "weights_file"]

WEIGHTS_DIR_ENV = "IMAGINE_WEIGHTS_DIR"
"""Environment variable: a folder that replaces the source tree's ``weights/``."""

SOURCE_WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
"""``weights/`` at the repository root."""


def weights_dir() -> Path:
    """``$IMAGINE_WEIGHTS_DIR`` when set and not empty, else ``SOURCE_WEIGHTS_DIR``."""
    value = os.environ.get(WEIGHTS_DIR_ENV, "").strip()
    return Path(value).expanduser() if value else SOURCE_WEIGHTS_DIR


def weights_file(name: str) -> Path:
    """``name`` (e.g. ``"inpaint.pt"``) in ``weights_dir()``; whether it exists is the
    caller's business (each says what to do when it is missing)."""
    return weights_dir() / name
