"""Theta* against 8-connected A* on the same maps: path length and time.

    .venv/bin/python bench/theta_star.py [--cases 5] [--reps 3] [--seed 0]

Maps: uniform random grids with 25 % obstacles, 256 x 256 and 1024 x 1024, corner to corner
(corners cleared; a seed whose corners are not connected is skipped), and the urban maps of
`bench/replan.py` (175 x 145, 256 x 256), start and goal near opposite corners. Both planners
use corner cutting (the project default). Lengths in cells (Theta*: Euclidean length of its
polyline; A*: its path cost). Times are the fastest of --reps runs, compile time excluded.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from replan import far_apart, urban_map  # noqa: E402

from planning.astar import astar_search  # noqa: E402
from planning.astar import warmup as astar_warmup  # noqa: E402
from planning.theta_star import theta_star  # noqa: E402
from planning.theta_star import warmup as theta_warmup  # noqa: E402

Cell = tuple[int, int]


def random_cases(n: int, count: int, rng: np.random.Generator):
    out = []
    while len(out) < count:
        occ = rng.random((n, n)) < 0.25
        occ[0, 0] = occ[-1, -1] = False
        if astar_search(occ, (0, 0), (n - 1, n - 1)).path is not None:
            out.append((occ, (0, 0), (n - 1, n - 1)))
    return out


def urban_cases(rows: int, cols: int, count: int, rng: np.random.Generator):
    out = []
    for _ in range(count):
        occ = urban_map(rows, cols, rng)
        out.append((occ, *far_apart(occ)))
    return out


def fastest(fn: Callable[[], object], reps: int) -> tuple[float, object]:
    best, result = np.inf, None
    for _ in range(reps):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best, result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=5, help="maps per kind (1024 x 1024: half)")
    ap.add_argument("--reps", type=int, default=3, help="timings per query (fastest kept)")
    ap.add_argument("--seed", type=int, default=0, help="map seed")
    args = ap.parse_args()
    astar_warmup()
    theta_warmup()
    rng = np.random.default_rng(args.seed)
    kinds = {
        "random 25 % 256x256": random_cases(256, args.cases, rng),
        "random 25 % 1024x1024": random_cases(1024, max(1, args.cases // 2), rng),
        "urban 175x145": urban_cases(175, 145, args.cases, rng),
        "urban 256x256": urban_cases(256, 256, args.cases, rng),
    }
    print(f"machine: {platform.machine()} {platform.python_version()}, seed {args.seed}")
    print(
        "| map | cases | A* length | Theta* length | Theta* / A* length | A* ms | Theta* ms | "
        "A* expansions | Theta* expansions | Theta* waypoints |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    med = statistics.median
    for name, cases in kinds.items():
        rows = []
        for occ, start, goal in cases:
            a_ms, a = fastest(lambda o=occ, s=start, g=goal: astar_search(o, s, g), args.reps)
            t_ms, t = fastest(lambda o=occ, s=start, g=goal: theta_star(o, s, g), args.reps)
            if t.length > a.cost * (1 + 1e-9):
                raise AssertionError(f"Theta* {t.length} longer than A* {a.cost} on {name}")
            rows.append(
                (
                    a.cost,
                    t.length,
                    t.length / a.cost,
                    a_ms,
                    t_ms,
                    a.expansions,
                    t.expansions,
                    len(t.waypoints),
                )
            )
        cols = list(zip(*rows, strict=True))
        print(
            f"| {name} | {len(cases)} | {med(cols[0]):.1f} | {med(cols[1]):.1f} | "
            f"{med(cols[2]):.4f} (min {min(cols[2]):.4f}, max {max(cols[2]):.4f}) | "
            f"{med(cols[3]):.2f} | {med(cols[4]):.2f} | {med(cols[5]):,.0f} | "
            f"{med(cols[6]):,.0f} | {med(cols[7]):.0f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
