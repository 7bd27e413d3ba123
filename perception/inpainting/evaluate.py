"""``imagine eval-inpaint``: the learned fill against simple fills, on the same cells.

Scores, accumulated over all evaluated pairs at the pairs' own resolution:

* ``miou_mask``: mean IoU over classes inside the inpaint mask (cells with ground truth),
  the method's metric; ``class_iou_mask`` per class (classes absent from the truth: null).
* ``miou_all``: mean IoU over every cell with ground truth (observed cells, the filled mask,
  and cells outside the hull, which every method leaves unknown and so gets wrong).
* ``obstacle_mask``: obstacle-vs-free accuracy, obstacle IoU, free IoU inside the mask.

Methods: ``ours`` (the network through ``Inpainter``), ``nearest``, ``majority`` and ``free``
(``baselines``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from perception.atomic import atomic_write_json, atomic_write_text
from perception.inpainting.baselines import BASELINES
from perception.inpainting.data import TargetSource, load_pair
from perception.inpainting.metrics import class_iou, confusion, mean_iou, obstacle_scores
from perception.labels import NUM_TRAIN, TRAIN_NAMES
from perception.render import render_bev, write_png

__all__ = [
    "evaluate_pairs",
    "results_markdown",
    "example_grid",
    "write_results",
    "default_fills",
    "Fill",
]

Fill = Callable[[np.ndarray, np.ndarray], np.ndarray]
EXAMPLE_COLUMNS = ("input", "ours", "nearest", "ground truth")


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def evaluate_pairs(
    files: Sequence[Path],
    fills: dict[str, Fill],
    target: TargetSource = "voxel",
    examples: int = 6,
    progress: bool = True,
) -> tuple[dict[str, Any], list[list[np.ndarray]]]:
    """Score every fill on every pair -> (results dict, example image rows).

    Example rows hold RGB images (input, ours, nearest, ground truth) for up to ``examples``
    pairs spread over the list (columns that have no such fill are skipped).
    """
    if not files:
        raise ValueError("no pairs to evaluate")
    names = list(fills)
    conf_mask = {n: np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64) for n in names}
    conf_all = {n: np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64) for n in names}
    seconds = {n: 0.0 for n in names}
    pick = set(np.linspace(0, len(files) - 1, min(examples, len(files))).round().astype(int))
    if examples <= 0:
        pick = set()
    rows: list[list[np.ndarray]] = []
    mask_cells = 0
    for i, path in enumerate(tqdm(files, desc="eval-inpaint", disable=not progress)):
        inp, mask, tgt = load_pair(path, target)
        hole = mask & (inp == 0)
        mask_cells += int((hole & (tgt > 0)).sum())
        preds: dict[str, np.ndarray] = {}
        for n in names:
            t0 = time.perf_counter()
            pred = np.asarray(fills[n](inp, mask))
            seconds[n] += time.perf_counter() - t0
            if pred.shape != inp.shape:
                raise ValueError(f"fill {n!r} returned shape {pred.shape} for {inp.shape}")
            preds[n] = pred
            conf_mask[n] += confusion(pred, tgt, hole)
            conf_all[n] += confusion(pred, tgt)
        if i in pick:
            row = [render_bev(inp, mask)]
            row += [render_bev(preds[n]) for n in ("ours", "nearest") if n in preds]
            row.append(render_bev(tgt))
            rows.append(row)
    results: dict[str, Any] = {
        "pairs": len(files),
        "example_columns": ["input"]
        + [n for n in ("ours", "nearest") if n in names]
        + ["ground truth"],
        "target": target,
        "mask_cells_with_truth": mask_cells,
        "methods": {},
    }
    for n in names:
        iou = class_iou(conf_mask[n])
        results["methods"][n] = {
            "miou_mask": _num(mean_iou(conf_mask[n])),
            "miou_all": _num(mean_iou(conf_all[n])),
            "obstacle_mask": {k: _num(v) for k, v in obstacle_scores(conf_mask[n]).items()},
            "class_iou_mask": {TRAIN_NAMES[c + 1]: _num(iou[c]) for c in range(len(iou))},
            "ms_per_pair": round(1000 * seconds[n] / len(files), 2),
        }
    return results, rows


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def results_markdown(results: dict[str, Any]) -> str:
    """Markdown tables (scores in percent) of an ``evaluate_pairs`` result."""
    methods = results["methods"]
    lines = [
        f"Pairs: {results['pairs']}, target: {results['target']}, mask cells with truth: "
        f"{results['mask_cells_with_truth']}",
        "",
        "| method | mIoU mask | mIoU all | obstacle acc mask | obstacle IoU mask | "
        "free IoU mask | ms/pair |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, r in methods.items():
        o = r["obstacle_mask"]
        lines.append(
            f"| {n} | {_pct(r['miou_mask'])} | {_pct(r['miou_all'])} | {_pct(o['accuracy'])} | "
            f"{_pct(o['obstacle_iou'])} | {_pct(o['free_iou'])} | {r['ms_per_pair']} |"
        )
    names = list(methods)
    lines += ["", "Per-class IoU inside the mask:", ""]
    lines.append("| class | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for cls in TRAIN_NAMES[1:]:
        vals = [methods[n]["class_iou_mask"][cls] for n in names]
        if all(v is None for v in vals):
            continue
        lines.append(f"| {cls} | " + " | ".join(_pct(v) for v in vals) + " |")
    return "\n".join(lines) + "\n"


def example_grid(
    rows: list[list[np.ndarray]], columns: Sequence[str] = EXAMPLE_COLUMNS
) -> np.ndarray:
    """Tile example rows (RGB images of one size) with 2-px black gaps and a title strip."""
    if not rows:
        raise ValueError("no example rows")
    h, w, _ = rows[0][0].shape
    gap, head = 2, 16
    ncol = len(rows[0])
    grid = np.zeros((head + len(rows) * (h + gap), ncol * (w + gap), 3), np.uint8)
    grid[:head] = 255
    for j in range(ncol):
        label = columns[j] if j < len(columns) else ""
        cv2.putText(grid, label, (j * (w + gap) + 2, head - 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            r0, c0 = head + i * (h + gap), j * (w + gap)
            grid[r0 : r0 + h, c0 : c0 + w] = img
    return grid


def write_results(out: str | Path, results: dict[str, Any], rows: list[list[np.ndarray]]) -> None:
    """``results.json``, ``results.md`` and ``examples.png`` into ``out`` (atomic writes)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", results_markdown(results))
    if rows:
        columns = results.get("example_columns", EXAMPLE_COLUMNS)
        write_png(out / "examples.png", example_grid(rows, columns))


def default_fills(ours: Fill | None) -> dict[str, Fill]:
    """``ours`` (when given) then the baselines."""
    fills: dict[str, Fill] = {} if ours is None else {"ours": ours}
    fills.update(BASELINES)
    return fills
