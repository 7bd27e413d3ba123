"""Cost of planning on beliefs: the trust-aware planner (sources + costs + weighted A*) against
the argmax map as walls (unit-cost A*), per query on real-size maps.

For each BEV pair of a folder (the network's output cached in a reproduce run, or computed),
plan from the sensor cell to the free cell farthest from it (octile distance) on the 256 x 256
map grid, and time (a) ``obstacle_grid`` + ``astar`` on the argmax map and (b) ``cell_sources``
+ ``trust_costs`` + ``astar(cell_cost=...)``, and (c) the same with a 0.4 m footprint
(``inflate``). Prints median / p95 milliseconds and the mean node expansions.

    .venv/bin/python bench/trust_planning.py --data data/pairs2 --sequences 10
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from perception.inpainting.data import find_pairs, load_pair
from perception.inpainting.infer import DEFAULT_WEIGHTS, Inpainter
from planning.astar import astar_search
from planning.belief import DEFAULT_TRUST, Footprint, cell_sources, inflate, trust_costs
from planning.grid import obstacle_grid
from planning.trials import sensor_cell


def _far_goal(free: np.ndarray, start: tuple[int, int]) -> tuple[int, int]:
    r, c = np.nonzero(free)
    dr, dc = np.abs(r - start[0]), np.abs(c - start[1])
    d = np.maximum(dr, dc) + (np.sqrt(2) - 1) * np.minimum(dr, dc)
    i = int(np.argmax(d))
    return int(r[i]), int(c[i])


def plan_once(name: str, classes: np.ndarray, res, start: tuple[int, int],
              goal: tuple[int, int], fp: Footprint | None) -> int:
    """One query from scratch (grids built inside, as a request does) -> node expansions."""
    if name == "argmax walls":
        occ = obstacle_grid(res.classes)
        occ[start] = occ[goal] = False
        return astar_search(occ, start, goal).expansions
    lethal, cost = trust_costs(cell_sources(classes, res.classes), res.obstacle_prob,
                               DEFAULT_TRUST)
    if fp is not None:
        lethal, cost = inflate(lethal, cost, fp, 0.2)
    lethal[start] = lethal[goal] = False
    return astar_search(lethal, start, goal, cell_cost=cost).expansions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--sequences", nargs="+", default=["10"])
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    files = find_pairs(args.data, [f"{int(s):02d}" for s in args.sequences])
    inp = Inpainter.load(args.weights, threads=2)
    times: dict[str, list[float]] = {"argmax walls": [], "trust-aware": [],
                                     "trust-aware + 0.4 m footprint": []}
    exp: dict[str, list[int]] = {k: [] for k in times}
    astar_search(np.zeros((4, 4), bool), (0, 0), (3, 3), cell_cost=np.ones((4, 4)))  # compile
    for f in files:
        classes, mask, _ = load_pair(f, "voxel")
        res = inp(classes, mask)
        start = sensor_cell(classes.shape)
        walls0 = obstacle_grid(res.classes)
        walls0[start] = False
        goal = _far_goal(~walls0, start)

        for name, fp in (("argmax walls", None), ("trust-aware", None),
                         ("trust-aware + 0.4 m footprint",
                          Footprint(robot_radius_m=0.4, inflation_radius_m=1.0))):
            best = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                e = plan_once(name, classes, res, start, goal, fp)
                best.append(time.perf_counter() - t0)
            times[name].append(1e3 * min(best))
            exp[name].append(e)
    print(f"{len(files)} maps (256 x 256, 0.2 m), sensor cell to the farthest free cell, best of "
          f"{args.repeat} per map; cost model {DEFAULT_TRUST.kind.value}:{DEFAULT_TRUST.lam:g}")
    print("| planner | median ms | p95 ms | mean expansions |")
    print("|---|---:|---:|---:|")
    for name, t in times.items():
        print(f"| {name} | {np.median(t):.2f} | {np.percentile(t, 95):.2f} | "
              f"{np.mean(exp[name]):.0f} |")


if __name__ == "__main__":
    main()
