"""The planning study of one scene (the method's Table 1 on one frame), run in a worker process.

A scene's maps, all brought to the planning grid (the map grid pooled by ``factor``; a coarse
cell is occupied if any fine cell is):

* ``input``: the sensor's BEV with unknown = free (the optimistic baseline);
* ``inpainted``: ours, the trust-aware belief (``planning.belief``): only observed obstacles
  are lethal, every imagined cell costs ``1 + lam * p`` (its obstacle probability), so it is
  never walled in where the baseline is not;
* ``argmax``: the network's argmax map with every imagined obstacle a wall (the method's
  column, kept as the ablation);
* ``nearest``: the nearest-label fill of the mask (``perception.inpainting.baselines``), walls;
* ``GT``: the ground truth, unknown = free (the robot drives over it).

Unknown cells outside the hull are free on every map. Trials (per start mode) are sampled on
the cells free on every map with a seed derived from (seed, sequence, frame), so a scene's
trials do not depend on which other scenes run or on how many worker processes there are.
The network's argmax is one of those maps, so two networks get different trials; with
``SceneJob.trials_on = "shared"`` they are sampled on the cells free on the baseline and the
truth only (what the trust-aware planner's lethal grid is for any network), so every network
plans the same trials and runs compare paired; a goal inside a walls column's imagined
obstacle then counts as that column's failure, as it would on a robot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.inpainting.baselines import nearest_fill
from planning.belief import TrustConfig, cell_sources, trust_costs
from planning.grid import UnknownPolicy, downsample_occupied, obstacle_grid
from planning.probabilistic import lambda_score, pool_cost
from planning.simulate import Outcome, SimConfig, TrialResult, simulate
from planning.trials import StartMode, TrialSet, common_free, sample_trials, sensor_cell

__all__ = [
    "COLUMNS",
    "BASELINE",
    "OURS",
    "GT",
    "ARGMAX",
    "NEAREST",
    "SceneMaps",
    "SceneJob",
    "LambdaJob",
    "scene_seed",
    "build_maps",
    "run_scene",
    "run_lambda_scene",
    "records_to_results",
]

BASELINE, OURS, ARGMAX, NEAREST, GT = "input", "inpainted", "argmax", "nearest", "GT"
COLUMNS: tuple[str, ...] = (BASELINE, OURS, ARGMAX, NEAREST, GT)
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


def trust_belief(
    classes: np.ndarray,
    inpainted: np.ndarray,
    obstacle_prob: np.ndarray,
    trust: TrustConfig,
    factor: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """The trust-aware belief on the planning grid: (lethal (h, w) bool, cost (h, w) float)."""
    lethal, cost = trust_costs(cell_sources(classes, inpainted), obstacle_prob, trust)
    return pool_cost(lethal, cost, factor)


def build_maps(
    classes: np.ndarray,
    mask: np.ndarray,
    inpainted: np.ndarray,
    obstacle_prob: np.ndarray,
    gt_classes: np.ndarray,
    trust: TrustConfig,
    factor: int = 1,
) -> SceneMaps:
    """The five columns of one scene from its map-resolution arrays (all (H, W)): the input's
    train ids and mask, the network's completed classes and obstacle probability, the truth."""
    free = UnknownPolicy.FREE

    def grid(c: np.ndarray) -> np.ndarray:
        return downsample_occupied(obstacle_grid(c, free), factor)

    lethal, cost = trust_belief(classes, inpainted, obstacle_prob, trust, factor)
    return SceneMaps(
        beliefs={
            BASELINE: grid(classes),
            OURS: lethal,
            ARGMAX: grid(inpainted),
            NEAREST: grid(nearest_fill(classes, mask)),
            GT: grid(gt_classes),
        },
        costs={OURS: cost},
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
    trials_on: str = "all"  # "all": free on every column's map (the method's); "shared"


def _walled_in(start: tuple[int, int]) -> TrialResult:
    """A trial whose goal lies inside a column's believed obstacle (possible with shared trials
    only): no plan can end there, so the robot finds no path before it moves."""
    return TrialResult(Outcome.NO_PATH, 0, 0, path=((int(start[0]), int(start[1])),), discovered=())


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
    if job.trials_on not in ("all", "shared"):
        raise ValueError(f"trials_on must be 'all' or 'shared', got {job.trials_on!r}")
    free = common_free(beliefs.values() if job.trials_on == "all"
                       else [beliefs[BASELINE], beliefs[GT]])
    sets = _trial_sets(free, job.trials, job.seed, job.sigma)
    doc: dict = {"shape": list(job.maps.gt.shape), "trials": {}, "records": {}}
    for ts in sets:
        results: dict[str, list[TrialResult]] = {}
        for name, belief in beliefs.items():
            cost = job.maps.costs.get(name)
            results[name] = [
                _walled_in(t.start) if belief[t.goal]  # only with shared trials
                else simulate(belief, job.maps.gt, t.start, t.goal, job.config, cell_cost=cost)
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
    """One training scene of the lambda search (picklable). ``classes`` / ``inpainted`` /
    ``obstacle_prob`` are at the map resolution, ``gt`` (bool) on the planning grid."""

    key: str
    classes: np.ndarray
    inpainted: np.ndarray
    obstacle_prob: np.ndarray
    gt: np.ndarray
    trusts: tuple[TrustConfig, ...]
    factor: int
    trials: int
    seed: int
    sigma: float
    config: SimConfig


def trust_label(t: TrustConfig) -> str:
    """A candidate's key in the search tables: ``linear:8`` or ``logodds:2``."""
    return f"{t.kind.value}:{t.lam:g}"


def run_lambda_scene(job: LambdaJob) -> dict:
    """Every candidate cost model on one training scene -> ``{"scores": {label: mean moves |
    None}, "reached": {label: count}, "replans": {label: mean over reached | None},
    "trials": n}`` (labels from ``trust_label``).

    Trials are sampled on the cells free on the lethal grid (the same for every candidate: only
    observed obstacles are lethal) and the GT."""
    lethal, _ = trust_belief(job.classes, job.inpainted, job.obstacle_prob, job.trusts[0],
                             job.factor)
    sets = _trial_sets(common_free([lethal, job.gt]), job.trials, job.seed, job.sigma)
    results: dict[str, list[TrialResult]] = {}
    for t in job.trusts:
        blocked, cost = trust_belief(job.classes, job.inpainted, job.obstacle_prob, t, job.factor)
        results[trust_label(t)] = [
            simulate(blocked, job.gt, tr.start, tr.goal, job.config, cell_cost=cost)
            for ts in sets for tr in ts.trials
        ]
    scores = lambda_score(results)

    def mean_replans(rs: list[TrialResult]) -> float | None:
        ok = [r.replans for r in rs if r.reached]
        return float(np.mean(ok)) if ok else None

    first = trust_label(job.trusts[0])
    return {
        "trials": len(results[first]),
        "scores": {str(k): v for k, v in scores.items()},
        "reached": {k: sum(r.reached for r in rs) for k, rs in results.items()},
        "replans": {k: mean_replans(rs) for k, rs in results.items()},
    }
