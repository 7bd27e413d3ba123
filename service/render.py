"""The PNG panel of one plan, like the method's figures: input BEV | completed BEV | obstacle
map with the path, start and goal, and a legend underneath (drawn with OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np

from perception.labels import INPAINT_RGB, NUM_TRAIN, TRAIN_NAMES, TRAIN_RGB, UNKNOWN_RGB
from perception.render import (
    FREE_RGB,
    GOAL_RGB,
    OBSTACLE_RGB,
    PATH_RGB,
    START_RGB,
    UNKNOWN_CELL_RGB,
    render_bev,
)
from planning.belief import CellSource
from planning.pipeline import PlanOutcome

__all__ = ["render_panel", "encode_png", "obstacle_image", "legend_entries", "SCALE_BAR_M"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TITLE_H = 26
_GAP = 8
_BG = (255, 255, 255)
_TEXT = (20, 20, 20)
# Obstacle-map colours (RGB). Free is a light cream, not white: white is the BEV panels' "to
# inpaint" (the method's convention), and the legend must tell the two apart.
# The obstacle-map scheme every figure shares (perception.render.OBSTACLE_MAP_RGB), plus the
# layers only the panel draws.
_FREE = FREE_RGB
_OBSTACLE = OBSTACLE_RGB
_IMAGINED = (150, 70, 160)  # an imagined cell of obstacle probability 1 (shaded by p)
_IMAGINED_LETHAL = (80, 0, 100)  # imagined cells made walls by lethal_confidence
_INFLATED = (150, 150, 150)  # lethal through the robot footprint
_UNKNOWN = UNKNOWN_CELL_RGB
_UNKNOWN_OCCUPIED = (120, 120, 120)
_PATH = PATH_RGB
_START = START_RGB  # teal: far from every class colour (vegetation and terrain are green)
_GOAL = GOAL_RGB
_SCALE_BAR = (0, 0, 0)
SCALE_BAR_M = 10.0
"""Length of the scale bar drawn on the obstacle panel (metres)."""


def obstacle_image(out: PlanOutcome) -> np.ndarray:
    """(H, W, 3) RGB of the belief A* planned on: observed free cream, observed obstacles dark
    (walls), imagined cells shaded from white to purple by their obstacle probability (costs,
    not walls), cells lethal only through the robot footprint mid grey, imagined cells made
    lethal by ``lethal_confidence`` deep purple, unknown cells light grey."""
    img = np.empty(out.grid.shape + (3,), np.uint8)
    img[:] = _FREE
    src = out.source
    unknown = src == CellSource.UNKNOWN
    img[unknown] = _UNKNOWN
    imagined = (src == CellSource.IMAGINED_FREE) | (src == CellSource.IMAGINED_OBSTACLE)
    p = np.nan_to_num(np.asarray(out.obstacle_prob, np.float64), nan=0.5)[imagined]
    shade = np.asarray(_FREE, np.float64) + p[:, None] * (
        np.asarray(_IMAGINED, np.float64) - np.asarray(_FREE, np.float64))
    img[imagined] = np.clip(np.rint(shade), 0, 255).astype(np.uint8)
    observed_obstacle = src == CellSource.OBSERVED_OBSTACLE
    img[out.occupied & ~observed_obstacle] = _INFLATED
    img[out.occupied & imagined] = _IMAGINED_LETHAL
    if out.unknown.value == "occupied":
        img[out.occupied & unknown] = _UNKNOWN_OCCUPIED
    img[observed_obstacle] = _OBSTACLE
    return img


def _up(img: np.ndarray, scale: int) -> np.ndarray:
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1) if scale > 1 else img.copy()


def _centre(cell: tuple[int, int], scale: int) -> tuple[int, int]:
    """BEV (row, col) -> pixel (x, y) of the cell centre in an image scaled by ``scale``."""
    return int(cell[1] * scale + scale // 2), int(cell[0] * scale + scale // 2)


def _draw_path(img: np.ndarray, out: PlanOutcome, scale: int) -> None:
    if out.path is not None and len(out.path) > 1:
        pts = np.array([_centre(c, scale) for c in out.path], np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, _PATH, max(1, scale), cv2.LINE_AA)
    r = max(3, 2 * scale)
    sx, sy = _centre(out.start_cell, scale)
    cv2.circle(img, (sx, sy), r + 1, (0, 0, 0), -1, cv2.LINE_AA)
    cv2.circle(img, (sx, sy), r, _START, -1, cv2.LINE_AA)
    gx, gy = _centre(out.goal_cell, scale)
    cv2.drawMarker(img, (gx, gy), _GOAL, cv2.MARKER_TILTED_CROSS, 3 * r, max(2, scale), cv2.LINE_AA)


def _titled(img: np.ndarray, title: str) -> np.ndarray:
    band = np.full((_TITLE_H, img.shape[1], 3), _BG, np.uint8)
    cv2.putText(band, title, (4, _TITLE_H - 8), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)
    return np.concatenate([band, img], axis=0)


def _legend(width: int, entries: list[tuple[tuple[int, int, int] | None, str]]) -> np.ndarray:
    """Swatches left to right, wrapping at ``width``; a ``None`` colour starts a new row with
    ``name`` as a heading."""
    sw, row_h, pad = 14, 20, 6
    boxes: list[tuple[int, int, tuple[int, int, int] | None, str]] = []
    x, y = pad, 4
    for rgb, name in entries:
        text_w = cv2.getTextSize(name, _FONT, 0.42, 1)[0][0]
        if rgb is None:  # heading: always its own row start
            if x > pad:
                x, y = pad, y + row_h
            boxes.append((x, y, None, name))
            x += text_w + 12
            continue
        w = sw + 5 + text_w + 16
        if x > pad and x + w > width:
            x, y = pad, y + row_h
        boxes.append((x, y, rgb, name))
        x += w
    img = np.full((y + row_h + 2, width, 3), _BG, np.uint8)
    for bx, by, rgb, name in boxes:
        if rgb is None:
            cv2.putText(img, name, (bx, by + sw - 2), _FONT, 0.42, _TEXT, 1, cv2.LINE_AA)
            continue
        colour = tuple(int(v) for v in rgb)
        cv2.rectangle(img, (bx, by), (bx + sw, by + sw), colour, -1)
        cv2.rectangle(img, (bx, by), (bx + sw, by + sw), (0, 0, 0), 1)
        cv2.putText(img, name, (bx + sw + 5, by + sw - 2), _FONT, 0.42, _TEXT, 1, cv2.LINE_AA)
    return img


def _rgb(colour: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (int(v) for v in colour)
    return r, g, b


def legend_entries(out: PlanOutcome) -> list[tuple[tuple[int, int, int] | None, str]]:
    """The legend, always the same entries in the same order (every class, every obstacle-map
    state), so panels of different scenes read alike; only the "unknown, planned as" entry
    follows the request's unknown policy. ``None`` colours are row headings."""
    as_occupied = out.unknown.value == "occupied"
    return [
        (None, "BEV:"),
        *[(_rgb(TRAIN_RGB[c]), TRAIN_NAMES[c]) for c in range(1, NUM_TRAIN)],
        (INPAINT_RGB, "to inpaint"),
        (UNKNOWN_RGB, "unknown (outside the sensor's view)"),
        (None, "obstacles:"),
        (_FREE, "free"),
        (_OBSTACLE, "observed obstacle (wall)"),
        (_IMAGINED, "imagined: shade = obstacle probability (a cost, not a wall)"),
        (_INFLATED, "robot footprint (wall)"),
        (_IMAGINED_LETHAL, "imagined above lethal confidence (wall)"),
        (_UNKNOWN_OCCUPIED if as_occupied else _UNKNOWN,
         "unknown, planned as " + ("occupied" if as_occupied else "free")),
        (_PATH, "path"),
        (_START, "start"),
        (_GOAL, "goal"),
    ]


def _draw_scale_bar(img: np.ndarray, resolution_m: float, scale: int) -> None:
    """A ``SCALE_BAR_M`` bar with its label in the bottom-left corner of a map image."""
    length = int(round(SCALE_BAR_M / resolution_m * scale))
    if length < 4 or length > img.shape[1] - 20:
        return  # a bar that does not fit would mislead more than none
    x0, y0 = 10, img.shape[0] - 12
    # A white halo so the bar reads on dark obstacle cells too.
    cv2.rectangle(img, (x0 - 2, y0 - 18), (x0 + length + 2, y0 + 6), _BG, -1)
    cv2.rectangle(img, (x0, y0), (x0 + length - 1, y0 + 3), _SCALE_BAR, -1)
    cv2.putText(img, f"{SCALE_BAR_M:g} m", (x0, y0 - 5), _FONT, 0.42, _TEXT, 1, cv2.LINE_AA)


def render_panel(out: PlanOutcome, scale: int = 2) -> np.ndarray:
    """One plan -> (H', W', 3) uint8 RGB panel (each map ``scale`` px per cell)."""
    before = _up(render_bev(out.input_classes, out.input_mask), scale)
    after = _up(render_bev(out.classes, out.input_mask & (out.classes == 0)), scale)
    obst = _up(obstacle_image(out), scale)
    _draw_path(obst, out, scale)
    _draw_scale_bar(obst, out.grid.resolution, scale)
    after_title = {
        "inpaint": f"inpainted ({out.model[0]})" if out.model else "inpainted",
        "free": "unknown = free",
        "occupied": "unknown = occupied",
    }[out.unknown.value]
    status = f"{out.length_m:.1f} m" if out.length_m is not None else "no path"
    panels = [
        _titled(before, f"input BEV ({out.input_kind})"),
        _titled(after, after_title),
        _titled(obst, f"obstacles + A* path: {status}"),
    ]
    h = panels[0].shape[0]
    gap = np.full((h, _GAP, 3), _BG, np.uint8)
    row = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    return np.concatenate([row, _legend(row.shape[1], legend_entries(out))], axis=0)


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("could not encode the panel as PNG")
    return buf.tobytes()
