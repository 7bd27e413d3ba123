"""Camera images through OpenCV, always RGB in memory (OpenCV itself is BGR)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.atomic import atomic_write_bytes
from perception.io._util import short_name

__all__ = ["read_image", "write_image", "image_size", "read_disparity_png"]


def read_image(path: str | Path) -> np.ndarray:
    """Read a colour image -> (H, W, 3) uint8 RGB (grey images are expanded to 3 channels)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{short_name(p)}: not a readable image")
    return np.ascontiguousarray(img[:, :, ::-1])


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write (H, W, 3) RGB or (H, W) grey uint8, format from the suffix (default .png), atomically."""
    p = Path(path)
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"write_image expects (H, W, 3) or (H, W) uint8, got {a.shape} {a.dtype}")
    if a.ndim == 3:
        a = a[:, :, ::-1]
    ok, buf = cv2.imencode(p.suffix or ".png", np.ascontiguousarray(a))
    if not ok:
        raise ValueError(f"could not encode image for {p}")
    atomic_write_bytes(p, buf.tobytes())


def image_size(path: str | Path) -> tuple[int, int]:
    """(W, H) of an image file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{short_name(p)}: not a readable image")
    return int(img.shape[1]), int(img.shape[0])


def read_disparity_png(path: str | Path) -> np.ndarray:
    """A KITTI-stereo disparity PNG (uint16 = round(d * 256), 0 = none) -> (H, W) float32 px,
    0 where there is no ground truth."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError(f"{short_name(p)}: expected a single-channel 16-bit disparity PNG")
    return raw.astype(np.float32) / 256.0
