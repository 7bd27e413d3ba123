"""Probabilistic fill: plan on the inpainting's obstacle probability instead of its argmax.

The argmax map turns every mask cell into a hard obstacle or free cell, so a wrong guess either
walls off a real gap or invites the planner into a dead end. Here the planner sees how sure the
network is:

* ``p`` = the per-cell obstacle probability (``InpaintResult.obstacle_prob``: 1 / 0 on observed
  obstacle / free cells, the network's estimate inside the mask, NaN outside the hull).
* Cells with ``p >= p_block`` are blocked (observed obstacles always, since their p is 1, and
  mask cells the network is nearly sure of); every other cell costs ``1 + lam * p`` per unit of
  move length (``astar(..., cell_cost=...)``: a move costs its length times the mean of its two
  cells' costs). Observed free cells cost 1.
* Cells outside the hull (NaN, nothing known) cost 1: the same optimistic "unknown = free" the
  other columns use there, so only the network's own output differs between the columns.
* While driving, sensing resets the cost of every cell seen free to 1 and blocks cells seen
  occupied (``simulate(..., cell_cost=...)``).

``lam`` is chosen on training scenes (``choose_lambda``), never on the test set.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from planning.grid import downsample_occupied
from planning.simulate import Outcome, SimConfig, TrialResult, simulate
from planning.trials import TrialSet

__all__ = [
    "ProbConfig",
    "DEFAULT_LAMBDAS",
    "cost_map",
    "pool_cost",
    "simulate_lambdas",
    "lambda_score",
    "choose_lambda",
]

DEFAULT_LAMBDAS: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
"""The grid searched for ``lam`` on training scenes (``imagine reproduce``)."""


@dataclass(frozen=True)
class ProbConfig:
    """Cost model of the probabilistic belief."""

    lam: float = 2.0  # extra cost per unit of obstacle probability
    p_block: float = 0.9  # cells at least this likely to be obstacles are blocked

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"lambda must be a finite number >= 0, got {self.lam}")
        if not (0.0 < self.p_block <= 1.0):
            raise ValueError(f"p_block must be in (0, 1], got {self.p_block}")


def cost_map(obstacle_prob: np.ndarray, config: ProbConfig) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle probability (H, W) float (NaN = unknown) -> (blocked (H, W) bool,
    cost (H, W) float64 >= 1, 1 on blocked cells). See the module docstring."""
    p = np.asarray(obstacle_prob, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"obstacle probability must be 2-D (rows, cols), got shape {p.shape}")
    p = np.nan_to_num(p, nan=0.0)
    if p.size and (p.min() < -1e-6 or p.max() > 1 + 1e-6):
        raise ValueError(
            f"obstacle probability must lie in [0, 1], got [{p.min():.3g}, {p.max():.3g}]"
        )
    p = np.clip(p, 0.0, 1.0)
    blocked = p >= config.p_block
    cost = 1.0 + config.lam * p
    cost[blocked] = 1.0
    return blocked, cost


def pool_cost(blocked: np.ndarray, cost: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Coarsen a (blocked, cost) belief by ``factor``: a coarse cell is blocked if any fine cell
    is (``downsample_occupied``) and costs the largest cost under it (padding costs 1)."""
    blocked_c = downsample_occupied(blocked, factor)
    f = int(factor)
    if f == 1:
        return blocked_c, np.asarray(cost, dtype=np.float64).copy()
    h, w = cost.shape
    hc, wc = blocked_c.shape
    padded = np.ones((hc * f, wc * f), np.float64)
    padded[:h, :w] = cost
    cost_c = padded.reshape(hc, f, wc, f).max(axis=(1, 3))
    cost_c[blocked_c] = 1.0
    return blocked_c, cost_c


def simulate_lambdas(
    obstacle_prob: np.ndarray,
    gt: np.ndarray,
    trials: Sequence[TrialSet],
    lambdas: Sequence[float],
    p_block: float,
    config: SimConfig = SimConfig(),
    factor: int = 1,
) -> dict[float, list[TrialResult]]:
    """Every trial (of every set) on the probabilistic belief for each ``lam``.

    ``obstacle_prob`` is at the map resolution, ``gt`` (bool) and the trials at the planning
    resolution (map pooled by ``factor``). -> {lam: results in trial order}.
    """
    out: dict[float, list[TrialResult]] = {}
    for lam in lambdas:
        blocked, cost = pool_cost(*cost_map(obstacle_prob, ProbConfig(lam, p_block)), factor)
        out[float(lam)] = [
            simulate(blocked, gt, t.start, t.goal, config, cell_cost=cost)
            for ts in trials
            for t in ts.trials
        ]
    return out


def lambda_score(results: Mapping[float, Sequence[TrialResult]]) -> dict[float, float | None]:
    """One scene's score per ``lam``: mean moves over the trials that reached the goal under
    every ``lam`` (paired, so all candidates are scored on the same trials); None if none did."""
    lams = list(results)
    n = {len(results[lam]) for lam in lams}
    if len(n) != 1:
        raise ValueError("lambda_score: every lambda needs the same trials")
    ok = np.ones(n.pop(), bool)
    for lam in lams:
        ok &= np.array([r.outcome is Outcome.REACHED for r in results[lam]], bool)
    if not ok.any():
        return {lam: None for lam in lams}
    return {
        lam: float(np.mean([r.moves for r, k in zip(results[lam], ok, strict=True) if k]))
        for lam in lams
    }


def choose_lambda(scene_scores: Sequence[Mapping[float, float | None]]) -> tuple[float, dict]:
    """Pick ``lam`` with the smallest mean (over scenes) of the per-scene scores
    (``lambda_score``); scenes without a score are left out; ties go to the smaller ``lam``.

    -> (lam, {lam: mean score}). ValueError when no scene has a score.
    """
    usable = [s for s in scene_scores if all(v is not None for v in s.values())]
    if not usable:
        raise ValueError("no training scene had a trial that reached the goal for every lambda")
    lams = sorted(usable[0])
    means = {lam: float(np.mean([s[lam] for s in usable])) for lam in lams}
    best = min(lams, key=lambda lam: (means[lam], lam))
    return best, means
