"""The PNG panel of one plan, like the method's figures: input BEV | completed BEV | obstacle
map with the path, start and goal, and a legend underneath (drawn with OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np

from perception.labels import TRAIN_NAMES, TRAIN_RGB
from perception.render import render_bev
from planning.belief import CellSource
from service.plan import PlanOutcome

__all__ = ["render_panel", "encode_png", "obstacle_image"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TITLE_H = 26
_GAP = 8
_BG = (255, 255, 255)
_TEXT = (20, 20, 20)
# Obstacle-map colours (RGB).
_FREE = (255, 255, 255)
_OBSTACLE = (40, 40, 40)
_IMAGINED = (150, 70, 160)  # an imagined cell of obstacle probability 1 (shaded by p)
_IMAGINED_LETHAL = (80, 0, 100)  # imagined cells made walls by lethal_confidence
_INFLATED = (150, 150, 150)  # lethal through the robot footprint
_UNKNOWN = (200, 200, 200)
_UNKNOWN_OCCUPIED = (120, 120, 120)
_PATH = (230, 30, 30)
_START = (0, 170, 0)
_GOAL = (30, 80, 255)


def obstacle_image(out: PlanOutcome) -> np.ndarray:
    """(H, W, 3) RGB of the belief A* planned on: observed free white, observed obstacles dark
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


def _legend(width: int, entries: list[tuple[tuple[int, int, int], str]]) -> np.ndarray:
    sw, row_h = 14, 20
    text_w = max(cv2.getTextSize(name, _FONT, 0.42, 1)[0][0] for _, name in entries)
    col_w = sw + text_w + 20
    per_row = max(1, width // col_w)
    n_rows = -(-len(entries) // per_row)
    img = np.full((n_rows * row_h + 6, width, 3), _BG, np.uint8)
    for k, (rgb, name) in enumerate(entries):
        x = 6 + (k % per_row) * col_w
        y = 4 + (k // per_row) * row_h
        colour = tuple(int(v) for v in rgb)
        cv2.rectangle(img, (x, y), (x + sw, y + sw), colour, -1)
        cv2.rectangle(img, (x, y), (x + sw, y + sw), (0, 0, 0), 1)
        cv2.putText(img, name, (x + sw + 5, y + sw - 2), _FONT, 0.42, _TEXT, 1, cv2.LINE_AA)
    return img


def render_panel(out: PlanOutcome, scale: int = 2) -> np.ndarray:
    """One plan -> (H', W', 3) uint8 RGB panel (each map ``scale`` px per cell)."""
    before = _up(render_bev(out.input_classes, out.input_mask), scale)
    after = _up(render_bev(out.classes, out.input_mask & (out.classes == 0)), scale)
    obst = _up(obstacle_image(out), scale)
    _draw_path(obst, out, scale)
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
    present = np.union1d(np.unique(out.input_classes), np.unique(out.classes))
    entries: list[tuple[tuple[int, int, int], str]] = [
        (tuple(int(v) for v in TRAIN_RGB[c]), TRAIN_NAMES[c]) for c in present.tolist() if c
    ]
    as_occupied = out.unknown.value == "occupied"
    entries += [
        ((255, 255, 255), "to inpaint"),
        ((100, 100, 100), "unknown"),
        (_OBSTACLE, "observed obstacle (wall)"),
        (_IMAGINED, "imagined: shade = obstacle probability (a cost, not a wall)"),
    ]
    if bool((out.occupied & (out.source != CellSource.OBSERVED_OBSTACLE)).any()):
        entries += [(_INFLATED, "robot footprint (wall)"),
                    (_IMAGINED_LETHAL, "imagined above lethal confidence (wall)")]
    entries += [
        (_UNKNOWN_OCCUPIED if as_occupied else _UNKNOWN,
         "unknown, planned as " + ("occupied" if as_occupied else "free")),
        (_PATH, "path"),
        (_START, "start"),
        (_GOAL, "goal"),
    ]
    return np.concatenate([row, _legend(row.shape[1], entries)], axis=0)


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("could not encode the panel as PNG")
    return buf.tobytes()
