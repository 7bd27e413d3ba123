"""BEV colour images in the method's convention, and back.

Encoding: observed cells take their class colour (SemanticKITTI RGB), unknown cells inside the
inpaint mask are white (255,255,255), other unknown cells grey (100,100,100).

Decoding (paper PNGs are anti-aliased): each pixel snaps to the nearest of the class colours,
white and grey within ``tolerance`` (Euclidean RGB). A pixel farther than that from every
palette colour (e.g. black, text, other blends) is treated as unknown outside the hull: it is
neither trusted as a class nor sent to the inpainter.

Obstacle maps share one colour scheme, ``OBSTACLE_MAP_RGB`` (the colours of the service PNG
panel's legend): free a light cream (not white, the BEV's "to inpaint"), obstacles near black,
unknown light grey, with a red path, a teal start marker and a blue goal. ``obstacle_rgb``
draws a class grid in it (the reproduction's Figure 4 obstacle row).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.atomic import atomic_write_bytes
from perception.labels import (
    DECODE_RGB,
    DECODE_TRAIN,
    INPAINT_RGB,
    OBSTACLE_TRAIN,
    TRAIN_RGB,
    UNKNOWN_RGB,
)

__all__ = [
    "render_bev",
    "decode_bev",
    "read_bev_png",
    "write_png",
    "obstacle_rgb",
    "OBSTACLE_MAP_RGB",
    "FREE_RGB",
    "OBSTACLE_RGB",
    "UNKNOWN_CELL_RGB",
    "PATH_RGB",
    "START_RGB",
    "GOAL_RGB",
]

RGB = tuple[int, int, int]

# Obstacle-map colours (RGB), those of the service panel's legend. Free is a light cream, not
# white: white is the BEV panels' "to inpaint" (the method's convention), and a legend must
# tell the two apart.
FREE_RGB: RGB = (250, 244, 222)
OBSTACLE_RGB: RGB = (40, 40, 40)
UNKNOWN_CELL_RGB: RGB = (200, 200, 200)  # an obstacle map's unknown; the BEV's is UNKNOWN_RGB
PATH_RGB: RGB = (230, 30, 30)
START_RGB: RGB = (0, 200, 200)  # teal: far from every class colour (vegetation, terrain green)
GOAL_RGB: RGB = (30, 80, 255)
OBSTACLE_MAP_RGB: dict[str, RGB] = {
    "free": FREE_RGB,
    "obstacle": OBSTACLE_RGB,
    "unknown": UNKNOWN_CELL_RGB,
    "path": PATH_RGB,
    "start": START_RGB,
    "goal": GOAL_RGB,
}
"""The obstacle-map scheme by role, e.g. for a legend."""


def render_bev(classes: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Train-id grid (H, W) uint8 + optional inpaint mask (H, W) bool -> RGB image (H, W, 3)."""
    classes = np.asarray(classes)
    if classes.ndim != 2:
        raise ValueError(f"render_bev expects a 2-D class grid, got shape {classes.shape}")
    rgb = TRAIN_RGB[classes.astype(np.intp)].copy()
    unknown = classes == 0
    rgb[unknown] = UNKNOWN_RGB
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != classes.shape:
            raise ValueError(f"mask shape {mask.shape} != classes shape {classes.shape}")
        rgb[unknown & mask] = INPAINT_RGB
    return rgb


def obstacle_rgb(classes: np.ndarray) -> np.ndarray:
    """Train ids (H, W) -> obstacle map RGB (H, W, 3): obstacle classes ``OBSTACLE_RGB``,
    other classes ``FREE_RGB``, unknown (0) ``UNKNOWN_CELL_RGB``."""
    classes = np.asarray(classes)
    if classes.ndim != 2:
        raise ValueError(f"obstacle_rgb expects a 2-D class grid, got shape {classes.shape}")
    img = np.empty((*classes.shape, 3), np.uint8)
    img[:] = UNKNOWN_CELL_RGB
    img[classes > 0] = FREE_RGB
    img[OBSTACLE_TRAIN[classes.astype(np.intp)]] = OBSTACLE_RGB
    return img


def decode_bev(rgb: np.ndarray, tolerance: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """RGB image (H, W, 3) -> (train ids (H, W) uint8, inpaint mask (H, W) bool)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {rgb.shape}")
    palette = np.concatenate([DECODE_RGB, np.array([INPAINT_RGB, UNKNOWN_RGB], np.int32)])
    ids = np.concatenate([DECODE_TRAIN, np.array([0, 0], np.uint8)])
    white, grey = len(DECODE_TRAIN), len(DECODE_TRAIN) + 1
    h, w, _ = rgb.shape
    # Quantise through a colour LUT of unique pixels: paper PNGs have few distinct colours.
    flat = rgb.reshape(-1, 3).astype(np.int32)
    # Pack each colour into one int: a 1-D unique is ~10x faster than np.unique(axis=0).
    packed = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    uniq_packed, inverse = np.unique(packed, return_inverse=True)
    uniq = np.stack([uniq_packed >> 16, (uniq_packed >> 8) & 255, uniq_packed & 255], axis=1)
    d2 = ((uniq[:, None, :] - palette[None, :, :]) ** 2).sum(-1)
    best = d2.argmin(1)
    far = d2[np.arange(len(uniq)), best] > tolerance**2
    best[far] = grey
    inverse = inverse.reshape(-1)
    cls_u = ids[best]
    mask_u = best == white
    return cls_u[inverse].reshape(h, w), mask_u[inverse].reshape(h, w)


def read_bev_png(path: str | Path, tolerance: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """Read a method-convention BEV PNG -> (train ids (H, W) uint8, inpaint mask (H, W) bool)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return decode_bev(img[:, :, ::-1], tolerance)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB (H, W, 3) or grey (H, W) uint8 image atomically (temp file, then rename)."""
    path = Path(path)
    arr = np.asarray(rgb)
    if arr.ndim == 3:
        arr = arr[:, :, ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise ValueError(f"could not encode PNG for {path}")
    atomic_write_bytes(path, buf.tobytes())
