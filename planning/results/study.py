"""The planning study of one scene (the method's Table 1 on one frame), run in a worker process.

A scene's maps, all brought to the planning grid (the map grid pooled by ``factor``; a coarse
cell is occupied if any fine cell is):

* ``input``: the sensor's BEV with unknown = free (the optimistic baseline);
* ``inpainted``: the network's argmax map (ours, the method's column);
* ``nearest``: the nearest-label fill of the mask (``perception.inpainting.baselines``);
* ``probabilistic``: blocked where the obstacle probability >= p_block, else costed
  (``planning.probabilistic``);
* ``GT``: the ground truth, unknown = free (the robot drives over it).

Unknown cells outside the hull are free on every map. Trials (per start mode) are sampled on
the cells free on every map with a seed derived from (seed, sequence, frame), so a scene's
trials do not depend on which other scenes run or on how many worker processes there are.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.inpainting.baselines import nearest_fill
from planning.grid import UnknownPolicy, downsample_occupied, obstacle_grid
from planning.probabilistic import ProbConfig, cost_map, lambda_score, pool_cost, simulate_lambdas
from planning.simulate import Outcome, SimConfig, TrialResult, simulate
from planning.trials import StartMode, TrialSet, common_free, sample_trials, sensor_cell

__all__ = [
    "COLUMNS",
    "BASELINE",
    "OURS",
    "GT",
    "PROBABILISTIC",
    "SceneMaps",
    "SceneJob",
    "LambdaJob",
    "scene_seed",
    "build_maps",
    "run_scene",
    "run_lambda_scene",
    "records_to_results",
]

BASELINE, OURS, NEAREST, PROBABILISTIC, GT = "input", "inpainted", "nearest", "probabilistic", "GT"
COLUMNS: tuple[str, ...] = (BASELINE, OURS, NEAREST, PROBABILISTIC, GT)
MODES: tuple[StartMode, ...] = (StartMode.FIXED, StartMode.RANDOM)


def scene_seed(seed: int, sequence: str, frame: str) -> int:
    """A 32-bit seed for one scene's trials, from the run's seed and the frame's identity."""
    return int(np.random.SeedSequence([int(seed), int(sequence), int(frame)]).generate_state(1)[0])


@dataclass(frozen=True, eq=False)
class SceneMaps:
    """One scene on the planning grid: bool beliefs (True = obstacle) by column, GT included,
    and the cost grid of the columns that plan with costs."""

    beliefs: dict[str, np.ndarray]
    costs: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def gt(self) -> np.ndarray:
        return self.beliefs[GT]


def build_maps(
    classes: np.ndarray,
    mask: np.ndarray,
    inpainted: np.ndarray,
    obstacle_prob: np.ndarray,
    gt_classes: np.ndarray,
    prob: ProbConfig,
    factor: int = 1,
) -> SceneMaps:
    """The five columns of one scene from its map-resolution arrays (all (H, W)): the input's
    train ids and mask, the network's completed classes and obstacle probability, the truth."""
    free = UnknownPolicy.FREE

    def grid(c: np.ndarray) -> np.ndarray:
        return downsample_occupied(obstacle_grid(c, free), factor)

    blocked, cost = pool_cost(*cost_map(obstacle_prob, prob), factor)
    return SceneMaps(
        beliefs={
            BASELINE: grid(classes),
            OURS: grid(inpainted),
            NEAREST: grid(nearest_fill(classes, mask)),
            PROBABILISTIC: blocked,
            GT: grid(gt_classes),
        },
        costs={PROBABILISTIC: cost},
    )


def _trial_sets(free: np.ndarray, n: int, seed: int, sigma: float) -> tuple[TrialSet, ...]:
    return tuple(
        sample_trials(free, n, mode, seed, center=sensor_cell(free.shape), sigma=sigma)
        for mode in MODES
    )


@dataclass(frozen=True, eq=False)
class SceneJob:
    """Everything a worker needs for one scene (picklable)."""

    key: str
    maps: SceneMaps
    trials: int
    seed: int
    sigma: float
    config: SimConfig


def _flat(cells: Sequence[tuple[int, int]]) -> list[int]:
    return np.asarray(cells, dtype=np.int64).reshape(-1).tolist()


def _figure_trial(results: Mapping[str, list[TrialResult]]) -> int:
    """The trial Figure 5 shows: among trials reached on every map, the one whose baseline
    drive is longest relative to the GT drive (ties: the first); trial 0 if none."""
    n = len(results[GT])
    ok = [all(results[m][i].reached for m in results) for i in range(n)]
    gaps = [results[BASELINE][i].moves - results[GT][i].moves if ok[i] else -1 for i in range(n)]
    return int(np.argmax(gaps)) if any(ok) else 0


def run_scene(job: SceneJob) -> dict:
    """Simulate every trial of both start modes on every column -> a JSON-ready dict:
    ``{"shape", "trials": {mode: TrialSet dict}, "records": {mode: {column: {"outcome",
    "moves", "replans"}}}, "figure": {column: drive of the Figure-5 trial (fixed start)}}``."""
    beliefs = job.maps.beliefs
    free = common_free(beliefs.values())
    sets = _trial_sets(free, job.trials, job.seed, job.sigma)
    doc: dict = {"shape": list(job.maps.gt.shape), "trials": {}, "records": {}}
    for ts in sets:
        results: dict[str, list[TrialResult]] = {}
        for name, belief in beliefs.items():
            cost = job.maps.costs.get(name)
            results[name] = [
                simulate(belief, job.maps.gt, t.start, t.goal, job.config, cell_cost=cost)
                for t in ts.trials
            ]
        doc["trials"][ts.mode.value] = ts.to_dict()
        doc["records"][ts.mode.value] = {
            name: {
                "outcome": [r.outcome.value for r in rs],
                "moves": [r.moves for r in rs],
                "replans": [r.replans for r in rs],
            }
            for name, rs in results.items()
        }
        if ts.mode is StartMode.FIXED:
            i = _figure_trial(results)
            doc["figure"] = {
                "trial": i,
                "start": list(ts.trials[i].start),
                "goal": list(ts.trials[i].goal),
                "drives": {
                    name: {
                        "outcome": rs[i].outcome.value,
                        "moves": rs[i].moves,
                        "replans": rs[i].replans,
                        "path": _flat(rs[i].path),
                        "discovered": _flat(rs[i].discovered),
                    }
                    for name, rs in results.items()
                },
            }
    return doc


def records_to_results(records: Mapping[str, Sequence]) -> list[TrialResult]:
    """One column's stored records -> TrialResults carrying outcome, moves and replans (no
    cells), enough for ``planning.evaluate.summarize``."""
    return [
        TrialResult(Outcome(o), int(m), int(r), path=(), discovered=())
        for o, m, r in zip(records["outcome"], records["moves"], records["replans"], strict=True)
    ]


@dataclass(frozen=True, eq=False)
class LambdaJob:
    """One training scene of the lambda search (picklable). ``obstacle_prob`` is at the map
    resolution, ``gt`` (bool) on the planning grid."""

    key: str
    obstacle_prob: np.ndarray
    gt: np.ndarray
    lambdas: tuple[float, ...]
    p_block: float
    factor: int
    trials: int
    seed: int
    sigma: float
    config: SimConfig


def run_lambda_scene(job: LambdaJob) -> dict:
    """Every lambda on one training scene -> ``{"scores": {lam: mean moves | None},
    "reached": {lam: count}, "replans": {lam: mean over reached | None}, "trials": n}``.

    Trials are sampled on the cells free on the blocked grid (the same for every lambda) and
    the GT."""
    blocked, _ = pool_cost(*cost_map(job.obstacle_prob, ProbConfig(1.0, job.p_block)), job.factor)
    sets = _trial_sets(common_free([blocked, job.gt]), job.trials, job.seed, job.sigma)
    results = simulate_lambdas(
        job.obstacle_prob, job.gt, sets, job.lambdas, job.p_block, job.config, job.factor
    )
    scores = lambda_score(results)

    def mean_replans(rs: list[TrialResult]) -> float | None:
        ok = [r.replans for r in rs if r.reached]
        return float(np.mean(ok)) if ok else None

    return {
        "trials": len(results[float(job.lambdas[0])]),
        "scores": {str(lam): s for lam, s in scores.items()},
        "reached": {str(lam): sum(r.reached for r in rs) for lam, rs in results.items()},
        "replans": {str(lam): mean_replans(rs) for lam, rs in results.items()},
    }
