"""The Table-1 study: run every trial on every map, summarise as the method does, print the
table and draw the driven paths (the method's Figure 5).

Statistics (the method's): path steps mean (std) over the trials that reached the goal, replans
mean (std) over the same trials, replans mean (std) over the trials in which no path was found,
plus the success rate (reached / all; "budget" trials count as failures). std is the population
standard deviation (numpy's default, ddof=0). Path steps are reported as *moves*; the method
counted visited cells including the start (moves + 1), so its numbers are 1 higher.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perception.render import FREE_RGB, GOAL_RGB, OBSTACLE_RGB, PATH_RGB, START_RGB, write_png
from planning.simulate import Outcome, SimConfig, TrialResult, simulate
from planning.trials import TrialSet

__all__ = [
    "Stat",
    "MapSummary",
    "summarize",
    "run_study",
    "markdown_table",
    "draw_paths",
    "write_paths_png",
    "titled",
    "PATHS_LEGEND",
    "safe_name",
]


@dataclass(frozen=True)
class Stat:
    """Mean and population std of ``n`` values; both None when n == 0."""

    mean: float | None
    std: float | None
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Stat:
        if len(values) == 0:
            return cls(None, None, 0)
        a = np.asarray(values, dtype=np.float64)
        return cls(float(a.mean()), float(a.std()), len(a))

    def fmt(self, digits: int = 1) -> str:
        """``mean (std)`` as in the method's table; ``-`` with no values."""
        if self.n == 0:
            return "-"
        return f"{self.mean:.{digits}f} ({self.std:.{digits}f})"

    def to_dict(self) -> dict:
        return {"mean": self.mean, "std": self.std, "n": self.n}


@dataclass(frozen=True)
class MapSummary:
    """One column of Table 1."""

    trials: int
    reached: int
    no_path: int
    budget: int
    steps: Stat  # moves, over reached trials
    replans: Stat  # over reached trials
    replans_no_path: Stat  # over no-path trials

    @property
    def success_rate(self) -> float:
        return self.reached / self.trials if self.trials else math.nan

    def to_dict(self) -> dict:
        return {
            "trials": self.trials,
            "reached": self.reached,
            "no_path": self.no_path,
            "budget": self.budget,
            "success_rate": self.success_rate,
            "path_steps_moves": self.steps.to_dict(),
            "replans": self.replans.to_dict(),
            "replans_no_path": self.replans_no_path.to_dict(),
        }


def summarize(results: Sequence[TrialResult]) -> MapSummary:
    """The method's statistics over one map's trials."""
    reached = [r for r in results if r.outcome is Outcome.REACHED]
    no_path = [r for r in results if r.outcome is Outcome.NO_PATH]
    return MapSummary(
        trials=len(results),
        reached=len(reached),
        no_path=len(no_path),
        budget=sum(r.outcome is Outcome.BUDGET for r in results),
        steps=Stat.of([r.moves for r in reached]),
        replans=Stat.of([r.replans for r in reached]),
        replans_no_path=Stat.of([r.replans for r in no_path]),
    )


def run_study(
    beliefs: Mapping[str, np.ndarray],
    gt: np.ndarray,
    trials: TrialSet,
    config: SimConfig = SimConfig(),
    *,
    progress: bool = True,
    desc: str | None = None,
    costs: Mapping[str, np.ndarray] | None = None,
) -> dict[str, list[TrialResult]]:
    """Simulate every trial on every belief grid (name -> (H, W) bool) over ``gt`` (H, W) bool.

    ``costs``: name -> (H, W) float cell costs >= 1 for the beliefs planned with costs (the
    trust-aware ones). ``config.planner`` picks the planner (ValueError for Theta* with
    costs). Returns name -> results in trial order. Include the ground truth among ``beliefs``
    to get the GT column.
    """
    costs = costs or {}
    out: dict[str, list[TrialResult]] = {name: [] for name in beliefs}
    bar = tqdm(
        total=len(trials) * len(beliefs),
        desc=desc or f"trials ({trials.mode.value} start)",
        unit="trial",
        disable=not progress,
        leave=False,
    )
    with bar:
        for t in trials.trials:
            for name, belief in beliefs.items():
                out[name].append(
                    simulate(belief, gt, t.start, t.goal, config, cell_cost=costs.get(name))
                )
                bar.update()
    return out


_ROWS = (
    ("path steps (moves)", lambda s: s.steps.fmt()),
    ("replans", lambda s: s.replans.fmt()),
    ("replans (no path found)", lambda s: s.replans_no_path.fmt()),
    ("success", lambda s: f"{s.reached}/{s.trials} ({100 * s.success_rate:.0f}%)"),
)


def markdown_table(
    summaries: Mapping[str, MapSummary], title: str | None = None, *, planner: str = "A*"
) -> str:
    """Markdown table in the layout of the method's Table 1: one column per map. ``planner``:
    the simulated robot's planner, as the footnote names it."""
    names = list(summaries)
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| | " + " | ".join(names) + " |")
    lines.append("|---|" + "---:|" * len(names))
    for label, cell in _ROWS:
        lines.append(f"| {label} | " + " | ".join(cell(summaries[n]) for n in names) + " |")
    budget = {n: s.budget for n, s in summaries.items() if s.budget}
    lines.append("")
    lines.append(
        "mean (std) over trials that reached the goal; replans (no path found) over trials "
        f"where {planner} found no path. Path steps are moves (the method counted cells visited, "
        "moves + 1)."
    )
    if budget:
        lines.append(
            "Step budget exceeded (counted as failed): "
            + ", ".join(f"{n} {k}" for n, k in budget.items())
            + "."
        )
    return "\n".join(lines) + "\n"


# Figure colours (RGB): the obstacle-map scheme of the service's PNG panel (perception.render);
# discovered obstacles and failed paths have colours of their own.
_FREE = FREE_RGB
_OBST = OBSTACLE_RGB
_DISCOVERED = (200, 0, 200)
_PATH_OK = PATH_RGB
_PATH_FAIL = (240, 150, 0)
_START = START_RGB
_GOAL = GOAL_RGB


def draw_paths(
    belief: np.ndarray,
    results: Sequence[TrialResult],
    trials: TrialSet,
    *,
    min_size: int = 600,
) -> np.ndarray:
    """The driven paths over a belief obstacle grid (H, W) bool -> RGB image (uint8).

    Free cream, belief obstacles dark grey, obstacles discovered online (in any trial)
    magenta, paths that reached the goal red, failed ones orange, starts teal dots, goals blue
    crosses (the service panel's scheme, ``perception.render.OBSTACLE_MAP_RGB``). The
    grid is upscaled by an integer factor so the image is at least ``min_size`` px on its long
    side.
    """
    belief = np.asarray(belief, dtype=bool)
    h, w = belief.shape
    k = max(1, math.ceil(min_size / max(h, w)))
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _FREE
    img[belief] = _OBST
    for r in results:
        if r.discovered:
            cells = np.asarray(r.discovered)
            img[cells[:, 0], cells[:, 1]] = _DISCOVERED
    img = np.ascontiguousarray(np.repeat(np.repeat(img, k, axis=0), k, axis=1))
    thick = max(1, k // 3)

    def px(cell: tuple[int, int]) -> tuple[int, int]:
        return int((cell[1] + 0.5) * k), int((cell[0] + 0.5) * k)  # cv2 wants (x, y)

    for r in results:
        pts = np.array([px(c) for c in r.path], np.int32).reshape(-1, 1, 2)
        colour = _PATH_OK if r.reached else _PATH_FAIL
        cv2.polylines(img, [pts], False, colour, thick, lineType=cv2.LINE_AA)
    rad = max(2, k)
    for t in trials.trials:
        cv2.circle(img, px(t.start), rad, _START, -1, lineType=cv2.LINE_AA)
        cv2.drawMarker(img, px(t.goal), _GOAL, cv2.MARKER_CROSS, 2 * rad + 2, max(1, k // 2))
    return img


PATHS_LEGEND: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("free", _FREE),
    ("believed obstacle", _OBST),
    ("discovered obstacle", _DISCOVERED),
    ("path (reached)", _PATH_OK),
    ("path (failed)", _PATH_FAIL),
    ("start", _START),
    ("goal", _GOAL),
)
"""What ``draw_paths`` colours mean, in the order the legend shows them."""


def titled(img: np.ndarray, title: str, legend: Sequence[tuple[str, tuple[int, int, int]]] = ()
           ) -> np.ndarray:
    """(H, W, 3) uint8 RGB figure -> the same with a title strip above and, when ``legend``
    (label, RGB) pairs are given, a legend strip of colour swatches below (wrapped to the
    figure's width)."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.45
    w = img.shape[1]
    top = np.full((26, w, 3), 255, np.uint8)
    cv2.putText(top, title, (6, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    rows: list[list[tuple[str, tuple[int, int, int], int]]] = [[]]
    x = 6
    for label, rgb in legend:
        (tw, _), _ = cv2.getTextSize(label, font, scale, 1)
        item = 14 + 4 + tw + 14
        if x + item > w and rows[-1]:
            rows.append([])
            x = 6
        rows[-1].append((label, rgb, x))
        x += item
    parts = [top, img]
    if legend:
        bottom = np.full((22 * len(rows) + 4, w, 3), 255, np.uint8)
        for i, row in enumerate(rows):
            y = 4 + 22 * i
            for label, rgb, x0 in row:
                cv2.rectangle(bottom, (x0, y + 3), (x0 + 13, y + 16), tuple(int(v) for v in rgb), -1)
                cv2.rectangle(bottom, (x0, y + 3), (x0 + 13, y + 16), (120, 120, 120), 1)
                cv2.putText(bottom, label, (x0 + 18, y + 15), font, scale, (0, 0, 0), 1,
                            cv2.LINE_AA)
        parts.append(bottom)
    return np.ascontiguousarray(np.concatenate(parts, axis=0))


def write_paths_png(
    path: str | Path,
    belief: np.ndarray,
    results: Sequence[TrialResult],
    trials: TrialSet,
    title: str | None = None,
) -> None:
    """``draw_paths`` written atomically as a PNG; with ``title``, titled and with the legend
    (``PATHS_LEGEND``)."""
    img = draw_paths(belief, results, trials)
    if title is not None:
        img = titled(img, title, PATHS_LEGEND)
    write_png(path, img)


def safe_name(name: str) -> str:
    """A map name as a file-name part (anything outside [A-Za-z0-9_.-] becomes '_')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "_"
