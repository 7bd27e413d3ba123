"""Start/goal pairs for the planning study, sampled once and shared by every map compared.

Two start modes, as in the method:

* ``fixed``: the start is drawn from a Gaussian (sigma in cells, default 10) around a given cell,
  the sensor's (for a BEV map the middle of the left edge); the goal is uniform.
* ``random``: start and goal uniform.

"Uniform" means uniform over the cells that are free on every map compared (``common_free``);
a Gaussian draw that falls outside the grid or on a cell not free on every map is redrawn, and
pairs with start == goal are redrawn. The stream is a numpy ``Generator`` seeded by
``(seed, mode)``, so a seed gives the same pairs for the same free mask, and the two modes do
not share draws. Sets are saved to JSON (atomically) so several runs use exactly the same pairs.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_json

__all__ = [
    "StartMode",
    "Trial",
    "TrialSet",
    "common_free",
    "sensor_cell",
    "sample_trials",
    "save_trials",
    "load_trials",
    "check_trials_free",
]

Cell = tuple[int, int]
_FORMAT = "planning-trials/1"


class StartMode(StrEnum):
    FIXED = "fixed"  # Gaussian around the sensor cell
    RANDOM = "random"  # uniform


_MODE_STREAM = {StartMode.FIXED: 1, StartMode.RANDOM: 2}


@dataclass(frozen=True)
class Trial:
    start: Cell  # (row, col)
    goal: Cell  # (row, col)


@dataclass(frozen=True)
class TrialSet:
    """The pairs of one start mode on a grid of ``shape`` (rows, cols)."""

    mode: StartMode
    seed: int
    shape: tuple[int, int]
    trials: tuple[Trial, ...]
    center: Cell | None = None  # fixed mode: the Gaussian's centre (row, col)
    sigma: float | None = None  # fixed mode: its standard deviation, cells

    def __len__(self) -> int:
        return len(self.trials)

    def to_dict(self) -> dict:
        return {
            "mode": self.mode.value,
            "seed": self.seed,
            "shape": list(self.shape),
            "center": None if self.center is None else list(self.center),
            "sigma": self.sigma,
            "trials": [[list(t.start), list(t.goal)] for t in self.trials],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> TrialSet:
        try:
            pairs = tuple(
                Trial((int(s[0]), int(s[1])), (int(g[0]), int(g[1]))) for s, g in d["trials"]
            )
            center = d.get("center")
            return cls(
                mode=StartMode(d["mode"]),
                seed=int(d["seed"]),
                shape=(int(d["shape"][0]), int(d["shape"][1])),
                trials=pairs,
                center=None if center is None else (int(center[0]), int(center[1])),
                sigma=None if d.get("sigma") is None else float(d["sigma"]),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed trial set: {exc!r}") from None


def common_free(occupied_grids: Iterable[np.ndarray]) -> np.ndarray:
    """Cells free on every obstacle grid (each (H, W) bool, True = occupied) -> (H, W) bool."""
    grids = [np.asarray(g, dtype=bool) for g in occupied_grids]
    if not grids:
        raise ValueError("common_free needs at least one grid")
    shape = grids[0].shape
    for g in grids[1:]:
        if g.shape != shape:
            raise ValueError(f"obstacle grids differ in shape: {shape} vs {g.shape}")
    occupied = np.logical_or.reduce(grids) if len(grids) > 1 else grids[0]
    return ~occupied


def sensor_cell(shape: tuple[int, int]) -> Cell:
    """Where the sensor (x = 0, y = 0) sits on a BEV map of ``shape``: middle of the left edge,
    image row ``rows - 1 - rows // 2`` (the ROS row ``rows // 2``: y = 0 opens that row)."""
    return int(shape[0]) - 1 - int(shape[0]) // 2, 0


def sample_trials(
    free: np.ndarray,
    n: int,
    mode: StartMode | str,
    seed: int,
    *,
    center: Sequence[int] | None = None,
    sigma: float = 10.0,
    max_draws: int = 100_000,
) -> TrialSet:
    """Sample ``n`` (start, goal) pairs on the cells ``free`` (H, W) bool allows.

    ``fixed`` mode draws starts from N(center, sigma^2 I) (cells), default centre
    ``sensor_cell(free.shape)``. ValueError if too few free cells or no free cell near the
    centre within ``max_draws`` Gaussian draws.
    """
    free = np.asarray(free, dtype=bool)
    if free.ndim != 2:
        raise ValueError(f"free mask must be 2-D, got shape {free.shape}")
    if n < 1:
        raise ValueError(f"number of trials must be >= 1, got {n}")
    mode = StartMode(mode)
    flat = np.flatnonzero(free)
    if len(flat) < 2:
        raise ValueError(f"only {len(flat)} cells are free on every map; need at least 2")
    rows, cols = free.shape
    rng = np.random.default_rng([int(seed), _MODE_STREAM[mode]])
    if mode is StartMode.FIXED:
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        cv = center if center is not None else sensor_cell(free.shape)
        if len(cv) != 2:
            raise ValueError(f"center must be a (row, col) pair, got {center!r}")
        c: Cell = (int(cv[0]), int(cv[1]))
    draws = 0

    def draw_start() -> Cell:
        nonlocal draws
        if mode is StartMode.RANDOM:
            k = int(flat[rng.integers(len(flat))])
            return divmod(k, cols)
        while True:
            draws += 1
            if draws > max_draws:
                raise ValueError(
                    f"no free start found near {c} (sigma {sigma}) in {max_draws} draws"
                )
            r, q = np.rint(rng.normal(c, sigma)).astype(int)
            if 0 <= r < rows and 0 <= q < cols and free[r, q]:
                return int(r), int(q)

    trials: list[Trial] = []
    while len(trials) < n:
        s = draw_start()
        g = divmod(int(flat[rng.integers(len(flat))]), cols)
        if g != s:
            trials.append(Trial(s, g))
    return TrialSet(
        mode=mode,
        seed=int(seed),
        shape=(rows, cols),
        trials=tuple(trials),
        center=c if mode is StartMode.FIXED else None,
        sigma=float(sigma) if mode is StartMode.FIXED else None,
    )


def check_trials_free(trials: TrialSet, free: np.ndarray) -> None:
    """ValueError naming the first trial whose start or goal is not free (or off the grid)."""
    free = np.asarray(free, dtype=bool)
    if tuple(trials.shape) != free.shape:
        raise ValueError(
            f"trials were sampled on a {trials.shape[0]}x{trials.shape[1]} grid, "
            f"the maps are {free.shape[0]}x{free.shape[1]}"
        )
    for i, t in enumerate(trials.trials):
        for name, (r, c) in (("start", t.start), ("goal", t.goal)):
            if not (0 <= r < free.shape[0] and 0 <= c < free.shape[1]) or not free[r, c]:
                raise ValueError(
                    f"{trials.mode.value} trial {i}: {name} {(r, c)} is not free on every map"
                )


def save_trials(path: str | Path, sets: Iterable[TrialSet]) -> None:
    """Write trial sets (one per start mode) to JSON, atomically."""
    sets = list(sets)
    modes = [s.mode for s in sets]
    if len(set(modes)) != len(modes):
        raise ValueError("save_trials: one trial set per start mode")
    atomic_write_json(path, {"format": _FORMAT, "sets": [s.to_dict() for s in sets]})


def load_trials(path: str | Path) -> dict[StartMode, TrialSet]:
    """Read trial sets written by ``save_trials`` -> {mode: set}."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such trials file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a JSON trials file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        raise ValueError(f"{path}: not a trials file (expected format '{_FORMAT}')")
    out: dict[StartMode, TrialSet] = {}
    for d in doc.get("sets", []):
        try:
            s = TrialSet.from_dict(d)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        out[s.mode] = s
    return out
