"""The replanning simulator: a robot drives a planned path over the ground truth, senses as it
goes, and replans whenever its path turns out blocked (the method's protocol, section 4 of the
paper). The method plans with A*; ``SimConfig.planner`` also offers D* Lite and Theta* (below).

Protocol, per trial:

1. The robot holds a *belief* obstacle grid (the map under test: raw scan, inpainted, ground
   truth) and stands on ``start``.
2. Step 0 senses before the first plan: the robot observes its surroundings when it is switched
   on, as the method's sensor does while driving (a replan triggered by what was visible from the
   start cell would otherwise count against the map).
3. It plans (A* by default, see *Planners*) from its cell to ``goal`` on the belief and moves one
   cell per step along the path.
4. Before every move it senses: every ``sense_every`` moves (default 2, the authors' choice) with
   the full 360-degree sensor of range ``sensor_range`` cells; on the other moves it still sees its
   8 neighbours. So the next path cell (always a neighbour) is known truthfully before it is
   entered and the robot can never enter a ground-truth obstacle.
5. Sensing writes the ground truth into the belief for every seen cell (seen obstacle -> occupied,
   seen free -> free). A cell is seen if it lies within ``sensor_range`` (Euclidean, in cells) and a
   ray from the robot's cell reaches it before (or at) the first ground-truth obstacle.
6. If a cell of the remaining path is now occupied in the belief, the robot replans from its
   current cell (one replan). If the planner finds no path the trial ends ``no_path``; a trial still
   driving after ``step_budget`` moves ends ``budget`` (a failure).

Counting: ``moves`` is the number of one-cell moves driven. The method's "path steps" counted
visited cells including the start, i.e. ``moves + 1`` (``TrialResult.visited``).

Planners (``Planner``, ``SimConfig.planner``):

* ``astar`` (default, the method's): 8-connected A* from scratch on every plan.
* ``dstar``: D* Lite (`planning.dstar_lite`), one planner per trial, kept across its replans:
  before each replan it gets the belief cells (and, with ``cell_cost``, the costs) that changed
  since its last plan and repairs only the affected part of its search. Every plan costs the same
  as A*'s on the same belief (same graph, same costs); among equal-cost paths it may pick
  another one, so a drive can differ from A*'s after the first tie.
* ``theta``: Theta* (`planning.theta_star`), any-angle, from scratch on every plan. The robot
  still moves one cell per step: each straight segment of the plan is driven through the cells
  it crosses, merged into diagonal moves where A*'s move rule allows (`drive_cells`; on open
  ground a segment of (dr, dc) takes max(|dr|, |dc|) moves). ``moves`` / ``path`` count those
  driven cells exactly as for the grid planners, and a believed obstacle on them triggers a
  replan as for A*. ``TrialResult.polyline`` holds the straight-line route driven (the
  waypoints reached plus every cell where it replanned), and ``length`` is that polyline's
  Euclidean length. Theta* has no cell costs: ``cell_cost`` with ``theta`` is a ValueError.

``TrialResult.length`` is the driven length in cells (Euclidean; for the grid planners the sum of
the 1 / sqrt(2) moves); ``expansions`` the planner's node expansions over all plans of the trial.

Rays are traced once per radius (``sensor_rays``); a sense step walks them in a compiled loop.
Rays are digital lines, so a diagonal chain of obstacle cells (touching only at corners) can be
seen through, exactly as an 8-connected A* with corner cutting can pass through it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numba
import numpy as np

from planning.astar import astar_search
from planning.dstar_lite import DStarLite
from planning.theta_star import drive_cells, path_length, theta_star

__all__ = [
    "Planner",
    "PLANNER_NAMES",
    "SimConfig",
    "Outcome",
    "TrialResult",
    "simulate",
    "sensor_rays",
    "visible_mask",
    "sense",
    "default_step_budget",
]

Cell = tuple[int, int]


def default_step_budget(shape: tuple[int, int]) -> int:
    """Moves allowed before a trial counts as cycling: 20 x (rows + cols).

    rows + cols bounds a monotone grid path corner to corner, so this is 10x the longest
    straight-ish crossing; the method's worst means are ~2x the optimum, and 20 x the number of
    cells (the issue's example) would let a cycling trial run for 500,000 moves on 175 x 145.
    """
    return 20 * (int(shape[0]) + int(shape[1]))


class Planner(StrEnum):
    """Which planner the simulated robot uses (see the module docstring)."""

    ASTAR = "astar"  # A* from scratch on every plan (default, the method's)
    DSTAR = "dstar"  # D* Lite, incremental across one trial's replans
    THETA = "theta"  # Theta*, any-angle; no cell costs


PLANNER_NAMES: dict[Planner, str] = {
    Planner.ASTAR: "A*",
    Planner.DSTAR: "D* Lite",
    Planner.THETA: "Theta*",
}


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings. Distances in cells."""

    sensor_range: float = 30.0  # 360-degree sensor radius, cells (the method: 30 pixels)
    sense_every: int = 2  # full sense every N moves (authors' code: 2; a real robot: 1)
    step_budget: int | None = None  # moves before "budget"; None = default_step_budget(shape)
    corner_cutting: bool = True  # passed to A*: diagonal moves past an occupied corner allowed
    planner: Planner = Planner.ASTAR  # a Planner or its value ("astar", "dstar", "theta")

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "planner", Planner(self.planner))
        except ValueError:
            raise ValueError(
                f"planner must be one of {', '.join(p.value for p in Planner)}, "
                f"got {self.planner!r}"
            ) from None
        if not (self.sensor_range >= 1.0 and math.isfinite(self.sensor_range)):
            raise ValueError(f"sensor_range must be >= 1 cell, got {self.sensor_range}")
        if int(self.sense_every) != self.sense_every or self.sense_every < 1:
            raise ValueError(f"sense_every must be an integer >= 1, got {self.sense_every}")
        if self.step_budget is not None and (
            int(self.step_budget) != self.step_budget or self.step_budget < 1
        ):
            raise ValueError(f"step_budget must be an integer >= 1, got {self.step_budget}")

    def budget_for(self, shape: tuple[int, int]) -> int:
        return int(self.step_budget) if self.step_budget is not None else default_step_budget(shape)


class Outcome(StrEnum):
    REACHED = "reached"
    NO_PATH = "no_path"  # the planner found no path on the belief (at the start or on a replan)
    BUDGET = "budget"  # still driving after the step budget: counted as failed


@dataclass(frozen=True)
class TrialResult:
    """One simulated drive. Cells are (row, col)."""

    outcome: Outcome
    moves: int  # one-cell moves driven
    replans: int  # plans after the first one
    path: tuple[Cell, ...]  # driven cells, start first (len = moves + 1)
    discovered: tuple[Cell, ...] = field(repr=False)  # cells the belief had free, sensed occupied
    planned_moves: int | None = None  # moves of the first plan (None: no path at the start)
    expansions: int = 0  # planner node expansions, all plans of the trial together
    # Theta*: the straight-line route driven (waypoints reached and replan cells), else None.
    polyline: tuple[Cell, ...] | None = field(default=None, repr=False)

    @property
    def length(self) -> float:
        """Driven length in cells: Euclidean length of ``polyline`` (Theta*) or of ``path``
        (8-connected moves of 1 or sqrt(2))."""
        return path_length(self.polyline if self.polyline is not None else self.path)

    @property
    def visited(self) -> int:
        """The method's "path steps": cells visited including the start (moves + 1)."""
        return self.moves + 1

    @property
    def reached(self) -> bool:
        return self.outcome is Outcome.REACHED

    def to_dict(self, with_cells: bool = True) -> dict:
        d: dict = {
            "outcome": self.outcome.value,
            "moves": self.moves,
            "replans": self.replans,
            "planned_moves": self.planned_moves,
            "discovered_obstacles": len(self.discovered),
            "length_cells": round(self.length, 6),
            "expansions": self.expansions,
        }
        if with_cells:
            d["path"] = [list(c) for c in self.path]
        return d


def _round_away(x: np.ndarray) -> np.ndarray:
    """Round half away from zero, so rays in mirrored directions are mirror images."""
    return (np.sign(x) * np.floor(np.abs(x) + 0.5)).astype(np.int64)


def _line(dr: int, dc: int) -> np.ndarray:
    """Digital line from (0, 0) (excluded) to (dr, dc) (included): (n, 2) offsets in order."""
    n = max(abs(dr), abs(dc))
    t = np.arange(1, n + 1, dtype=np.float64) / n
    return np.stack([_round_away(dr * t), _round_away(dc * t)], axis=1)


@functools.lru_cache(maxsize=16)
def sensor_rays(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays of a 360-degree sensor of ``radius`` cells, traced once per radius.

    Returns ``(dr, dc, length)``: ``dr``/``dc`` (n_rays, L) int32 cell offsets from the sensor
    along each ray, nearest first, padded past ``length[i]``; every cell (other than the sensor's
    own) within ``radius`` (Euclidean) lies on at least one ray. Rays go to the disk's boundary
    cells; any cell that no boundary ray crosses gets a ray of its own. A ray is cut at its first
    cell beyond ``radius`` (rounding can step just outside near the rim).
    """
    r_int = int(math.floor(radius))
    off = np.arange(-r_int, r_int + 1)
    gr, gc = np.meshgrid(off, off, indexing="ij")
    inside = gr**2 + gc**2 <= radius**2
    inside[r_int, r_int] = False
    # Boundary: inside cells with a 4-neighbour outside the disk.
    pad = np.pad(inside, 1)
    core = pad[1:-1, 1:-1]
    boundary = core & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])
    r2 = radius**2

    def trace(targets: np.ndarray) -> list[np.ndarray]:
        rays = []
        for a, b in targets:
            line = _line(int(a), int(b))
            far = (line**2).sum(1) > r2
            if far.any():
                line = line[: int(np.argmax(far))]
            if len(line):
                rays.append(line)
        return rays

    targets = np.stack([gr[boundary], gc[boundary]], axis=1)
    rays = trace(targets)
    covered = np.zeros_like(inside)
    for ray in rays:
        covered[ray[:, 0] + r_int, ray[:, 1] + r_int] = True
    missing = inside & ~covered
    rays += trace(np.stack([gr[missing], gc[missing]], axis=1))
    length = np.array([len(r) for r in rays], dtype=np.int32)
    width = int(length.max())
    dr = np.zeros((len(rays), width), dtype=np.int32)
    dc = np.zeros((len(rays), width), dtype=np.int32)
    for i, ray in enumerate(rays):
        dr[i, : len(ray)] = ray[:, 0]
        dc[i, : len(ray)] = ray[:, 1]
    for a in (dr, dc, length):
        a.setflags(write=False)
    return dr, dc, length


@numba.njit(cache=True, nogil=True)
def _sense_kernel(
    gt, belief, discovered, r0, c0, dr, dc, length, full, cost, has_cost
):  # pragma: no cover
    """Write seen ground truth into ``belief``; mark free->occupied flips in ``discovered``.

    Returns the number of cells that turned occupied. ``full`` False: only the 8 neighbours.
    ``has_cost``: seen free cells also get ``cost`` 1 (they are known free now).
    """
    rows, cols = gt.shape
    flips = 0
    # The robot's own cell and its 8 neighbours are always seen (nothing can hide an adjacent
    # cell), so the next move is always checked against the truth.
    for a in range(-1, 2):
        for b in range(-1, 2):
            r = r0 + a
            c = c0 + b
            if r < 0 or r >= rows or c < 0 or c >= cols:
                continue
            if gt[r, c]:
                if not belief[r, c]:
                    belief[r, c] = True
                    discovered[r, c] = True
                    flips += 1
            else:
                belief[r, c] = False
                if has_cost:
                    cost[r, c] = 1.0
    if not full:
        return flips
    for i in range(dr.shape[0]):
        for k in range(length[i]):
            r = r0 + dr[i, k]
            c = c0 + dc[i, k]
            if r < 0 or r >= rows or c < 0 or c >= cols:
                break
            if gt[r, c]:
                if not belief[r, c]:
                    belief[r, c] = True
                    discovered[r, c] = True
                    flips += 1
                break  # the obstacle is seen; what lies behind it is not
            belief[r, c] = False
            if has_cost:
                cost[r, c] = 1.0
    return flips


_NO_COST = np.ones((1, 1), np.float64)  # placeholder cost grid when planning without costs


def sense(
    gt: np.ndarray,
    belief: np.ndarray,
    cell: Cell,
    radius: float,
    discovered: np.ndarray | None = None,
    full: bool = True,
) -> int:
    """One sense step from ``cell``: update ``belief`` (H, W) bool in place from ``gt`` (H, W)
    bool; cells that flip free -> occupied are also set in ``discovered`` when given.

    Returns how many cells flipped to occupied. ``full=False`` senses only the 8 neighbours.
    """
    dr, dc, length = sensor_rays(float(radius))
    if discovered is None:
        discovered = np.zeros(gt.shape, dtype=bool)
    return int(
        _sense_kernel(
            gt,
            belief,
            discovered,
            int(cell[0]),
            int(cell[1]),
            dr,
            dc,
            length,
            full,
            _NO_COST,
            False,
        )
    )


def visible_mask(gt: np.ndarray, cell: Cell, radius: float) -> np.ndarray:
    """Cells (H, W) bool a sensor at ``cell`` sees on ``gt`` within ``radius`` cells."""
    gt = np.ascontiguousarray(gt, dtype=bool)
    # Seen cells are exactly those whose belief gets written: start from "everything occupied
    # and unseen" twice with opposite values and compare.
    a = np.zeros(gt.shape, dtype=bool)
    b = np.ones(gt.shape, dtype=bool)
    sense(gt, a, cell, radius)
    sense(gt, b, cell, radius)
    return (a == gt) & (b == gt)


def _check_cell(name: str, cell: Sequence[int], shape: tuple[int, int]) -> Cell:
    if len(cell) != 2:
        raise ValueError(f"{name} must be (row, col), got {cell!r}")
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {(r, c)} lies outside the {shape[0]}x{shape[1]} grid")
    return r, c


def _blocked(belief: np.ndarray, pr: np.ndarray, pc: np.ndarray, corner_cutting: bool) -> bool:
    """Does the path (cells ``pr``, ``pc``, the robot on the first) cross a believed obstacle?

    Without corner cutting a diagonal move is also blocked by an occupied orthogonal neighbour,
    as A* sees it.
    """
    if belief[pr[1:], pc[1:]].any():
        return True
    if corner_cutting:
        return False
    return bool(belief[pr[:-1], pc[1:]].any() or belief[pr[1:], pc[:-1]].any())


class _Plans:
    """The trial's planner behind one call, ``plan(belief, cost, pos)`` -> the cells to drive
    (start..goal, one 8-connected move apart) or None; ``expansions`` sums over the plans.

    ``waypoints`` (Theta* only): after a plan, the indices into the returned cells of the
    any-angle waypoints (for ``TrialResult.polyline``); None for the grid planners.
    """

    def __init__(self, config: SimConfig, goal: Cell, has_cost: bool) -> None:
        self.kind = config.planner
        self.goal = goal
        self.corner_cutting = config.corner_cutting
        self.has_cost = has_cost
        self.expansions = 0
        self.waypoints: list[int] | None = None
        self._dstar: DStarLite | None = None

    def plan(self, belief: np.ndarray, cost: np.ndarray, pos: Cell) -> list[Cell] | None:
        plan_cost = cost if self.has_cost else None
        if self.kind is Planner.ASTAR:
            res = astar_search(
                belief, pos, self.goal, corner_cutting=self.corner_cutting, cell_cost=plan_cost
            )
            self.expansions += res.expansions
            return res.path
        if self.kind is Planner.DSTAR:
            if self._dstar is None:
                self._dstar = DStarLite(
                    belief, self.goal, corner_cutting=self.corner_cutting, cell_cost=plan_cost
                )
            else:
                # Only what changed since the last plan; the search state is kept.
                self._dstar.update_belief(belief)
                if self.has_cost:
                    self._dstar.update_cost_grid(cost)
            res = self._dstar.search(pos)
            self.expansions += res.expansions
            return res.path
        th = theta_star(belief, pos, self.goal, corner_cutting=self.corner_cutting)
        self.expansions += th.expansions
        if th.waypoints is None:
            self.waypoints = None
            return None
        cells = drive_cells(belief, th.waypoints, corner_cutting=self.corner_cutting)
        where = {c: i for i, c in enumerate(cells)}
        self.waypoints = [where[w] for w in th.waypoints]
        return cells


def simulate(
    belief: np.ndarray,
    gt: np.ndarray,
    start: Sequence[int],
    goal: Sequence[int],
    config: SimConfig = SimConfig(),
    *,
    cell_cost: np.ndarray | None = None,
) -> TrialResult:
    """Drive from ``start`` to ``goal`` (row, col) planning on ``belief`` (H, W) bool (True =
    obstacle; copied, not changed) while the world is ``gt`` (H, W) bool. See the module doc.

    ``cell_cost`` (H, W) float >= 1 (copied, not changed): plan with these per-cell costs
    (``astar(..., cell_cost=...)``, e.g. a probabilistic belief; D* Lite takes the same costs).
    Every cell sensed free gets cost 1; replanning is triggered exactly as without costs (a
    believed obstacle on the path).

    ValueError if the grids differ in shape, start or goal lie outside the grid or on a
    ground-truth obstacle, the goal is an obstacle on the belief (no plan could ever end there;
    sample trials free on every map), or ``cell_cost`` is given with the Theta* planner (it
    plans on obstacle grids only).
    """
    gt = np.ascontiguousarray(gt, dtype=bool)
    belief = np.array(belief, dtype=bool, copy=True, order="C")
    if belief.shape != gt.shape or gt.ndim != 2:
        raise ValueError(f"belief shape {belief.shape} != ground-truth shape {gt.shape}")
    start = _check_cell("start", start, gt.shape)
    goal = _check_cell("goal", goal, gt.shape)
    for name, cell in (("start", start), ("goal", goal)):
        if gt[cell]:
            raise ValueError(f"{name} {cell} is a ground-truth obstacle")
    if belief[goal]:
        raise ValueError(f"goal {goal} is an obstacle on the belief map")
    has_cost = cell_cost is not None
    if has_cost and config.planner is Planner.THETA:
        raise ValueError(
            "the Theta* planner cannot plan with cell costs (it plans on obstacle grids only): "
            "use planner astar or dstar, or plan without cell_cost"
        )
    if has_cost:
        cost = np.array(cell_cost, dtype=np.float64, copy=True, order="C")
        if cost.shape != gt.shape:
            raise ValueError(f"cell_cost shape {cost.shape} != ground-truth shape {gt.shape}")
    else:
        cost = _NO_COST
    planner = _Plans(config, goal, has_cost)
    theta = config.planner is Planner.THETA
    dr, dc, length = sensor_rays(float(config.sensor_range))
    budget = config.budget_for(gt.shape)
    discovered = np.zeros(gt.shape, dtype=bool)
    polyline: list[Cell] = []  # Theta*: the straight-line route driven so far
    vertex = np.zeros(0, dtype=bool)  # Theta*: which plan cells are waypoints

    def finish(outcome: Outcome, driven: list[Cell], replans: int, planned: int | None):
        found = np.argwhere(discovered)
        if theta and polyline[-1] != driven[-1]:
            polyline.append(driven[-1])
        return TrialResult(
            outcome=outcome,
            moves=len(driven) - 1,
            replans=replans,
            path=tuple(driven),
            discovered=tuple((int(r), int(c)) for r, c in found),
            planned_moves=planned,
            expansions=planner.expansions,
            polyline=tuple(polyline) if theta else None,
        )

    def new_plan(plan: list[Cell]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pr = np.array([p[0] for p in plan], dtype=np.intp)
        pc = np.array([p[1] for p in plan], dtype=np.intp)
        is_vertex = np.zeros(len(plan), dtype=bool)
        if theta:
            is_vertex[planner.waypoints] = True
        return pr, pc, is_vertex

    pos = start
    driven: list[Cell] = [pos]
    polyline.append(pos)
    _sense_kernel(gt, belief, discovered, pos[0], pos[1], dr, dc, length, True, cost, has_cost)
    plan = planner.plan(belief, cost, pos)
    if plan is None:
        return finish(Outcome.NO_PATH, driven, 0, None)
    planned = len(plan) - 1
    replans = 0
    pr, pc, vertex = new_plan(plan)
    idx = 0  # plan[idx] is where the robot stands
    moves = 0
    while pos != goal:
        if moves >= budget:
            return finish(Outcome.BUDGET, driven, replans, planned)
        flips = 0
        if moves:  # step 0 was sensed before the first plan
            full = moves % config.sense_every == 0
            flips = _sense_kernel(
                gt, belief, discovered, pos[0], pos[1], dr, dc, length, full, cost, has_cost
            )
        # Only a free -> occupied flip can block the remaining path.
        if flips and _blocked(belief, pr[idx:], pc[idx:], config.corner_cutting):
            replans += 1
            if theta and polyline[-1] != pos:
                polyline.append(pos)  # the robot turns here
            plan = planner.plan(belief, cost, pos)
            if plan is None:
                return finish(Outcome.NO_PATH, driven, replans, planned)
            pr, pc, vertex = new_plan(plan)
            idx = 0
        idx += 1
        pos = (int(pr[idx]), int(pc[idx]))
        driven.append(pos)
        if theta and vertex[idx]:
            polyline.append(pos)
        moves += 1
    return finish(Outcome.REACHED, driven, replans, planned)
