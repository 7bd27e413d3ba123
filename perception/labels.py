"""The SemanticKITTI class table and vectorised lookups between raw ids, train ids and colours.

Facts from SemanticKITTI's class table (semantic-kitti.yaml). Two project decisions
(docs/ARCHITECTURE.md, *Conventions*) differ from the plain ``learning_map``:

* raw ``other-structure`` (52) maps to building (train 13) instead of being ignored;
* moving classes (raw 252-259) are dropped (train 0) by default: the world is assumed static.

BEV arrays hold train ids (uint8, 0 = no observation). Colours are RGB (the yaml lists BGR).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LabelClass",
    "CLASSES",
    "NUM_TRAIN",
    "TRAIN_NAMES",
    "TRAIN_RGB",
    "OBSTACLE_TRAIN",
    "FREE_TRAIN",
    "UNKNOWN_RGB",
    "INPAINT_RGB",
    "raw_to_train",
    "looks_like_train_ids",
    "KNOWN_RAW",
    "train_to_rgb",
    "rgb_to_train",
    "is_obstacle",
    "CITYSCAPES_NAMES",
    "CITYSCAPES_RGB",
    "CITYSCAPES_TO_TRAIN",
    "cityscapes_to_train",
    "TRAIN_TO_RAW",
]


@dataclass(frozen=True)
class LabelClass:
    """One row of the SemanticKITTI class table (rgb is RGB, not the yaml's BGR)."""

    raw: int
    name: str
    train: int
    rgb: tuple[int, int, int]
    moving: bool = False
    obstacle: bool = False


_O = True  # obstacle flag, for a readable table
CLASSES: tuple[LabelClass, ...] = (
    LabelClass(0, "unlabeled", 0, (0, 0, 0)),
    LabelClass(1, "outlier", 0, (255, 0, 0)),
    LabelClass(10, "car", 1, (100, 150, 245), obstacle=_O),
    LabelClass(11, "bicycle", 2, (100, 230, 245), obstacle=_O),
    LabelClass(13, "bus", 5, (100, 80, 250), obstacle=_O),
    LabelClass(15, "motorcycle", 3, (30, 60, 150), obstacle=_O),
    LabelClass(16, "on-rails", 5, (0, 0, 255), obstacle=_O),
    LabelClass(18, "truck", 4, (80, 30, 180), obstacle=_O),
    LabelClass(20, "other-vehicle", 5, (0, 0, 255), obstacle=_O),
    LabelClass(30, "person", 6, (255, 30, 30), obstacle=_O),
    LabelClass(31, "bicyclist", 7, (255, 40, 200), obstacle=_O),
    LabelClass(32, "motorcyclist", 8, (150, 30, 90), obstacle=_O),
    LabelClass(40, "road", 9, (255, 0, 255)),
    LabelClass(44, "parking", 10, (255, 150, 255)),
    LabelClass(48, "sidewalk", 11, (75, 0, 75)),
    LabelClass(49, "other-ground", 12, (175, 0, 75)),
    LabelClass(50, "building", 13, (255, 200, 0), obstacle=_O),
    LabelClass(51, "fence", 14, (255, 120, 50), obstacle=_O),
    # learning_map ignores other-structure; the method keeps it as an obstacle: building.
    LabelClass(52, "other-structure", 13, (255, 150, 0), obstacle=_O),
    LabelClass(60, "lane-marking", 9, (150, 255, 170)),
    LabelClass(70, "vegetation", 15, (0, 175, 0), obstacle=_O),
    LabelClass(71, "trunk", 16, (135, 60, 0), obstacle=_O),
    LabelClass(72, "terrain", 17, (150, 240, 80)),
    LabelClass(80, "pole", 18, (255, 240, 150), obstacle=_O),
    LabelClass(81, "traffic-sign", 19, (255, 0, 0), obstacle=_O),
    LabelClass(99, "other-object", 0, (50, 255, 255)),
    LabelClass(252, "moving-car", 1, (100, 150, 245), moving=True, obstacle=_O),
    LabelClass(253, "moving-bicyclist", 7, (255, 40, 200), moving=True, obstacle=_O),
    LabelClass(254, "moving-person", 6, (255, 30, 30), moving=True, obstacle=_O),
    LabelClass(255, "moving-motorcyclist", 8, (150, 30, 90), moving=True, obstacle=_O),
    LabelClass(256, "moving-on-rails", 5, (0, 0, 255), moving=True, obstacle=_O),
    LabelClass(257, "moving-bus", 5, (100, 80, 250), moving=True, obstacle=_O),
    LabelClass(258, "moving-truck", 4, (80, 30, 180), moving=True, obstacle=_O),
    LabelClass(259, "moving-other-vehicle", 5, (0, 0, 255), moving=True, obstacle=_O),
)

NUM_TRAIN = 20  # train ids 0..19, 0 = unknown / ignored

# learning_map_inv: train id -> canonical raw id (its name and colour are the train class's).
TRAIN_TO_RAW = np.array(
    [0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81], dtype=np.uint16
)
_BY_RAW = {c.raw: c for c in CLASSES}
TRAIN_NAMES: tuple[str, ...] = ("unknown",) + tuple(
    _BY_RAW[int(r)].name for r in TRAIN_TO_RAW[1:]
)
TRAIN_RGB = np.array([(0, 0, 0)] + [_BY_RAW[int(r)].rgb for r in TRAIN_TO_RAW[1:]], dtype=np.uint8)
"""(20, 3) uint8 RGB per train id; row 0 (unknown) is black and never drawn as such."""

OBSTACLE_TRAIN = np.zeros(NUM_TRAIN, dtype=bool)
for _c in CLASSES:
    if _c.obstacle and _c.train > 0:
        OBSTACLE_TRAIN[_c.train] = True
FREE_TRAIN = np.zeros(NUM_TRAIN, dtype=bool)
FREE_TRAIN[[9, 10, 11, 12, 17]] = True  # road, parking, sidewalk, other-ground, terrain

UNKNOWN_RGB = (100, 100, 100)  # unknown outside the hull (method's grey)
INPAINT_RGB = (255, 255, 255)  # unknown inside the hull: to inpaint (method's white)

_LUT_SIZE = 1 << 16
_RAW_TO_TRAIN_STATIC = np.zeros(_LUT_SIZE, dtype=np.uint8)
_RAW_TO_TRAIN_ALL = np.zeros(_LUT_SIZE, dtype=np.uint8)
for _c in CLASSES:
    _RAW_TO_TRAIN_ALL[_c.raw] = _c.train
    if not _c.moving:
        _RAW_TO_TRAIN_STATIC[_c.raw] = _c.train


def raw_to_train(raw: np.ndarray, drop_moving: bool = True) -> np.ndarray:
    """Raw SemanticKITTI ids (any int array; instance bits are stripped) -> train ids (uint8).

    Unlabelled, outlier and other-object become 0; with ``drop_moving`` so do moving classes.
    Unknown raw ids also become 0.
    """
    raw = np.asarray(raw)
    semantic = (raw.astype(np.int64) & 0xFFFF) if raw.dtype.kind in "iu" else raw.astype(np.int64)
    lut = _RAW_TO_TRAIN_STATIC if drop_moving else _RAW_TO_TRAIN_ALL
    return lut[semantic]


KNOWN_RAW = np.zeros(_LUT_SIZE, dtype=bool)
for _c in CLASSES:
    KNOWN_RAW[_c.raw] = True


def looks_like_train_ids(ids: np.ndarray) -> bool:
    """Do these labels hold train (learning) ids 0..19 rather than raw SemanticKITTI ids?

    True when every semantic id (lower 16 bits) is at most 19 and most of the non-zero ones
    are not raw ids at all (raw ids under 20 are only 0, 1, 10, 11, 13, 15, 16 and 18), so
    reading them as raw would drop most points.
    """
    sem = np.asarray(ids).astype(np.int64) & 0xFFFF
    nz = sem[sem > 0]
    if nz.size == 0 or int(nz.max()) > 19:
        return False
    return float(np.mean(~KNOWN_RAW[nz])) > 0.5


def train_to_rgb(train: np.ndarray) -> np.ndarray:
    """Train ids (..., ) -> RGB colours (..., 3) uint8. Id 0 becomes black."""
    return TRAIN_RGB[np.asarray(train, dtype=np.intp)]


def is_obstacle(train: np.ndarray) -> np.ndarray:
    """Bool array: which train ids are obstacles (the method's ``map_obstacles``)."""
    return OBSTACLE_TRAIN[np.asarray(train, dtype=np.intp)]


# Palette used to decode colour images: every distinct colour that can appear, with the train id
# it decodes to. Collisions: 255,0,0 is traffic-sign (not outlier); 0,0,255 is other-vehicle.
def _decode_palette() -> tuple[np.ndarray, np.ndarray]:
    colours: dict[tuple[int, int, int], int] = {}
    for c in CLASSES:
        if c.train == 0 or c.moving:
            continue
        colours.setdefault(c.rgb, c.train)
    colours[(255, 0, 0)] = 19
    colours[(0, 0, 255)] = 5
    rgb = np.array(list(colours.keys()), dtype=np.int32)
    ids = np.array(list(colours.values()), dtype=np.uint8)
    return rgb, ids


DECODE_RGB, DECODE_TRAIN = _decode_palette()


def rgb_to_train(rgb: np.ndarray, tolerance: float = 30.0) -> np.ndarray:
    """RGB image (..., 3) -> train ids (...) by nearest class colour within ``tolerance``.

    Pixels farther than ``tolerance`` (Euclidean RGB distance) from every class colour, and the
    white/grey/black "unknown" colours, decode to 0. Anti-aliased rims between two classes
    snap to the nearer one.
    """
    rgb = np.asarray(rgb)
    if rgb.shape[-1] != 3:
        raise ValueError(f"rgb_to_train expects (..., 3) colours, got shape {rgb.shape}")
    flat = rgb.reshape(-1, 3).astype(np.int32)
    # Distances to every palette colour; the palette is ~25 colours so this stays cheap.
    d2 = ((flat[:, None, :] - DECODE_RGB[None, :, :]) ** 2).sum(-1)
    best = d2.argmin(1)
    ids = DECODE_TRAIN[best].copy()
    ids[d2[np.arange(len(flat)), best] > tolerance**2] = 0
    return ids.reshape(rgb.shape[:-1])


# Cityscapes train ids (19 classes) -> SemanticKITTI train ids; sky -> 0 (dropped).
CITYSCAPES_NAMES: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
)  # fmt: skip
# Cityscapes train-id colours (RGB), ids 0..18, as the Cityscapes scripts define them.
CITYSCAPES_RGB = np.array(
    [
        (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153),
        (153, 153, 153), (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152),
        (70, 130, 180), (220, 20, 60), (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100),
        (0, 80, 100), (0, 0, 230), (119, 11, 32),
    ],
    dtype=np.uint8,
)  # fmt: skip
CITYSCAPES_TO_TRAIN = np.array(
    [9, 11, 13, 14, 14, 18, 19, 19, 15, 17, 0, 6, 7, 1, 4, 5, 5, 3, 2], dtype=np.uint8
)


def cityscapes_to_train(cs: np.ndarray) -> np.ndarray:
    """Cityscapes train ids (0..18; 255 = ignore) -> SemanticKITTI train ids (uint8, 0 = none)."""
    cs = np.asarray(cs, dtype=np.int64)
    out = np.zeros(cs.shape, dtype=np.uint8)
    valid = (cs >= 0) & (cs < len(CITYSCAPES_TO_TRAIN))
    out[valid] = CITYSCAPES_TO_TRAIN[cs[valid]]
    return out
