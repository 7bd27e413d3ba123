"""Helpers of the cost-model search of ``imagine reproduce`` (``planning.results``): pooling a
(lethal, cost) belief to a coarser planning grid, scoring candidates on a scene, and choosing
one over training scenes.

The cost model itself (which cells are lethal, what an imagined cell costs) is
``planning.belief``; candidates are keyed by a lambda or by a label such as ``"logodds:2"``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from planning.grid import downsample_occupied

if TYPE_CHECKING:  # planning.simulate pulls numba; ``imagine --help`` reads DEFAULT_LAMBDAS
    from planning.simulate import TrialResult

__all__ = [
    "DEFAULT_LAMBDAS",
    "pool_cost",
    "lambda_score",
    "choose_lambda",
]

DEFAULT_LAMBDAS: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
"""The grid searched for ``lam`` on training scenes (``imagine reproduce``)."""


def _order(key: Any) -> tuple:
    """Sort candidates by kind, then lambda: ``"linear:16"`` after ``"linear:2"``."""
    if isinstance(key, str) and ":" in key:
        kind, _, lam = key.partition(":")
        try:
            return (kind, float(lam))
        except ValueError:
            return (kind, float("inf"))
    return ("", float(key))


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


def lambda_score(results: Mapping[Any, Sequence[TrialResult]]) -> dict[Any, float | None]:
    """One scene's score per ``lam``: mean moves over the trials that reached the goal under
    every ``lam`` (paired, so all candidates are scored on the same trials); None if none did."""
    from planning.simulate import Outcome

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


def choose_lambda(scene_scores: Sequence[Mapping[Any, float | None]]) -> tuple[Any, dict]:
    """Pick the candidate with the smallest mean (over scenes) of the per-scene scores
    (``lambda_score``); scenes without a score are left out; ties go to the smaller lambda
    (within a kind, for ``"kind:lambda"`` labels).

    -> (lam, {lam: mean score}). ValueError when no scene has a score.
    """
    usable = [s for s in scene_scores if all(v is not None for v in s.values())]
    if not usable:
        raise ValueError("no training scene had a trial that reached the goal for every lambda")
    lams = sorted(usable[0], key=_order)
    means = {lam: float(np.mean([s[lam] for s in usable])) for lam in lams}
    best = min(lams, key=lambda lam: (means[lam], _order(lam)))
    return best, means
