"""Grid search of SGBM settings on synthetic pairs with ground-truth disparity.

    .venv/bin/python -m perception.stereo.tune --data data/synth --sequences 00-02 \
        --frames-per-sequence 2 [--threads 1] [--out runs/sgbm_search.json]

Every combination of ``num_disparities`` x ``block_size`` x (P1, P2 scale) x
``uniqueness_ratio`` (``DEFAULT_GRID``) runs on every pair; the others stay at the
``SgbmConfig`` defaults (LR check on). Scores are summed over the pairs
(``perception.stereo.metrics``); the winner has the lowest D1-all dense (an outlier or a
missing pixel counts as wrong: a sparse but clean map and a dense but noisy one are traded
off on one scale), ties broken by run time. Prints a Markdown table, best first.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import statistics
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perception.stereo.metrics import DisparityCounts, disparity_counts
from perception.stereo.sgbm import SgbmConfig, sgbm_disparity

__all__ = ["SearchGrid", "DEFAULT_GRID", "SearchRow", "grid_configs", "grid_search", "main"]


@dataclass(frozen=True)
class SearchGrid:
    """Values tried per setting; ``penalties`` are (p1_scale, p2_scale) pairs."""

    num_disparities: tuple[int, ...] = (96, 128)
    block_size: tuple[int, ...] = (3, 5, 7, 9)
    penalties: tuple[tuple[int, int], ...] = ((4, 32), (8, 32), (8, 96))
    uniqueness_ratio: tuple[int, ...] = (5, 10, 15)


DEFAULT_GRID = SearchGrid()


@dataclass(frozen=True)
class SearchRow:
    """One configuration's summed counts and its median run time per pair (ms)."""

    config: SgbmConfig
    counts: DisparityCounts
    ms: float

    def to_dict(self) -> dict:
        c = self.config
        return {"num_disparities": c.num_disparities, "block_size": c.block_size,
                "p1_scale": c.p1_scale, "p2_scale": c.p2_scale,
                "uniqueness_ratio": c.uniqueness_ratio, "ms": self.ms, **self.counts.to_dict()}


def grid_configs(grid: SearchGrid = DEFAULT_GRID, base: SgbmConfig = SgbmConfig()
                 ) -> list[SgbmConfig]:
    """Every combination of the grid over ``base``."""
    return [dataclasses.replace(base, num_disparities=n, block_size=b, p1_scale=p1,
                                p2_scale=p2, uniqueness_ratio=u)
            for n, b, (p1, p2), u in itertools.product(grid.num_disparities, grid.block_size,
                                                       grid.penalties, grid.uniqueness_ratio)]


def grid_search(pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                configs: Iterable[SgbmConfig], progress: bool = True) -> list[SearchRow]:
    """Score each config on (left, right, gt disparity) pairs -> rows sorted best first."""
    rows = []
    configs = list(configs)
    for cfg in tqdm(configs, desc="sgbm search", disable=not progress):
        total, times = DisparityCounts(), []
        for left, right, gt in pairs:
            t = time.perf_counter()
            disp = sgbm_disparity(left, right, cfg)
            times.append((time.perf_counter() - t) * 1e3)
            total = total + disparity_counts(disp, gt)
        rows.append(SearchRow(cfg, total, statistics.median(times)))
    return sorted(rows, key=lambda r: (r.counts.d1_all_dense, r.ms))


def _table(rows: Sequence[SearchRow], top: int) -> str:
    out = ["| rank | num_disp | block | P1, P2 scale | uniq | EPE px | D1-all % | density % | "
           "D1-all dense % | ms / pair |", "|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(rows[:top], 1):
        c, k = r.config, r.counts
        out.append(f"| {i} | {c.num_disparities} | {c.block_size} | {c.p1_scale}, {c.p2_scale} "
                   f"| {c.uniqueness_ratio} | {k.epe:.2f} | {100 * k.d1_all:.2f} | "
                   f"{100 * k.density:.1f} | {100 * k.d1_all_dense:.2f} | {r.ms:.0f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    from perception.io import read_disparity_png, read_image
    from perception.sequences import parse_sequences
    from perception.stereo.evaluate import stereo_frames

    ap = argparse.ArgumentParser(description="Grid search of SGBM settings on EPE / D1.")
    ap.add_argument("--data", type=Path, required=True, help="data set root (sequences/XX)")
    ap.add_argument("--sequences", default="00-02", help="sequences to draw pairs from")
    ap.add_argument("--frames-per-sequence", type=int, default=2,
                    help="pairs per sequence, evenly spaced (default 2)")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    ap.add_argument("--top", type=int, default=15, help="table rows to print (default 15)")
    ap.add_argument("--out", type=Path, default=None, help="write every row as JSON here")
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    a = ap.parse_args(argv)
    cv2.setNumThreads(a.threads)
    try:
        frames = stereo_frames(a.data, parse_sequences(a.sequences), a.frames_per_sequence)
    except (ValueError, FileNotFoundError) as exc:
        ap.exit(2, f"error: {exc}\n")
    pairs = [(read_image(f.file("image_2")), read_image(f.file("image_3")),
              read_disparity_png(f.file("disparity"))) for f in frames]
    rows = grid_search(pairs, grid_configs(), progress=not a.no_progress)
    names = ", ".join(f"{f.seq}/{f.frame:06d}" for f in frames)
    print(f"# SGBM grid search: {len(rows)} configs x {len(pairs)} pairs ({names}), "
          f"{a.threads} OpenCV thread(s)")
    print(_table(rows, a.top))
    default = next((r for r in rows if r.config == SgbmConfig()), None)
    if default is not None:
        print(f"\ncurrent default: rank {rows.index(default) + 1}, D1-all dense "
              f"{100 * default.counts.d1_all_dense:.2f} %, EPE {default.counts.epe:.2f} px")
    if a.out:
        from perception.atomic import atomic_write_json

        atomic_write_json(a.out, {"pairs": names, "rows": [r.to_dict() for r in rows]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
