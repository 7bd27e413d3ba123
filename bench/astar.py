"""Benchmark the grid A* against pyastar2d and scikit-image's MCP_Geometric.

Prints a Markdown table (median and min wall time per query, path cost, node expansions).
Maps: (a) 175 x 145 street-like maps (the method's planning size), start and goal far apart;
(b) 1024 x 1024 and (c) 2048 x 2048 uniform random grids with 25 % obstacles, corner to corner;
(d) weighted 1024 x 1024 grids: float cell costs of the trust-aware planner's log-odds model,
1 + 2 * -log(1 - p) with p a smooth random "imagined obstacle" probability field (0..0.95),
with 25 % and with 2 % lethal cells. Weighted rows check our cost against scikit-image's
MCP_Geometric (a Dijkstra with the same move cost, length x mean of the two cells' costs);
pyastar2d's weighted mode prices a move by the destination cell's weight with diagonals as 1,
a different cost model, so its row is a timing on the same cost grid only.
Numba compile time is excluded (the kernels are warmed up first); the time of the first call in
a fresh process is measured separately, with numba's on-disk cache and without it.

    .venv/bin/python bench/astar.py [--runs-small 30] [--runs-large 7] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning.astar import astar_search, path_cost, warmup  # noqa: E402

Cell = tuple[int, int]


@dataclass(frozen=True)
class Case:
    name: str
    occ: np.ndarray
    start: Cell
    goal: Cell
    cost: np.ndarray | None = None  # float cell costs >= 1 (weighted cases)


@dataclass
class Row:
    times: list[float]
    cost: float
    expansions: int | None
    note: str


def urban_map(rows: int, cols: int, rng: np.random.Generator) -> np.ndarray:
    """A plausible street map: a jittered road grid, building blocks with gaps, clutter."""
    occ = np.zeros((rows, cols), dtype=bool)

    def cuts(n: int) -> list[tuple[int, int]]:
        out, x = [], int(rng.integers(0, 12))
        while x < n:
            w = int(rng.integers(5, 10))  # road width (cells; ~1-2 m each)
            out.append((x, min(n, x + w)))
            x += w + int(rng.integers(22, 45))  # block size
        return out

    road_r, road_c = cuts(rows), cuts(cols)
    edges_r = [0] + [v for ab in road_r for v in ab] + [rows]
    edges_c = [0] + [v for ab in road_c for v in ab] + [cols]
    for r0, r1 in zip(edges_r[0::2], edges_r[1::2], strict=False):
        for c0, c1 in zip(edges_c[0::2], edges_c[1::2], strict=False):
            if r1 - r0 < 6 or c1 - c0 < 6:
                continue
            s = 2  # sidewalk left free around each block
            block = occ[r0 + s : r1 - s, c0 + s : c1 - s]
            block[:] = True
            h, w = block.shape
            if rng.random() < 0.4:  # courtyard
                block[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = False
            for _ in range(int(rng.integers(0, 3))):  # alleys between buildings
                if rng.random() < 0.5:
                    a = int(rng.integers(0, max(1, h - 3)))
                    block[a : a + 3, :] = False
                else:
                    a = int(rng.integers(0, max(1, w - 3)))
                    block[:, a : a + 3] = False
    for _ in range(rows * cols // 400):  # parked cars: 2 x 4 boxes
        r, c = int(rng.integers(0, rows - 4)), int(rng.integers(0, cols - 4))
        if rng.random() < 0.5:
            occ[r : r + 2, c : c + 4] = True
        else:
            occ[r : r + 4, c : c + 2] = True
    occ |= rng.random((rows, cols)) < 0.01  # poles, signs, trunks
    blobs = ndimage.binary_dilation(rng.random((rows, cols)) < 0.002, iterations=2)
    return occ | blobs  # vegetation


def far_apart(occ: np.ndarray) -> tuple[Cell, Cell]:
    """Free cells nearest to the top-left and bottom-right corners, in one 8-connected part."""
    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3)))
    big = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    cells = np.argwhere(labels == big)
    start = cells[np.argmin(cells.sum(axis=1))]
    goal = cells[np.argmax(cells.sum(axis=1))]
    return (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1]))


def random_case(n: int, rng: np.random.Generator) -> Case:
    occ = rng.random((n, n)) < 0.25
    occ[:3, :3] = occ[-3:, -3:] = False
    return Case(f"random {n}x{n}, 25 %", occ, (0, 0), (n - 1, n - 1))


def weighted_case(n: int, obstacles: float, rng: np.random.Generator) -> Case:
    """An n x n grid of imagined-obstacle costs (log-odds model, lambda 2) with a share of
    lethal cells, corner to corner."""
    field = ndimage.gaussian_filter(rng.random((n, n)), sigma=6.0)
    field = (field - field.min()) / (field.max() - field.min())
    p = np.clip(field * 1.6 - 0.5, 0.0, 0.95)  # about half the cells imagined free (p = 0)
    cost = 1.0 + 2.0 * -np.log1p(-p)
    occ = rng.random((n, n)) < obstacles
    occ[:3, :3] = occ[-3:, -3:] = False
    return Case(f"weighted {n}x{n}, {obstacles:.0%} lethal", occ, (0, 0), (n - 1, n - 1), cost)


def methods(case: Case) -> dict[str, Callable[[], tuple[float, int | None, str]]]:
    import pyastar2d
    from skimage.graph import MCP_Geometric

    occ, s, t = case.occ, case.start, case.goal
    base = np.ones(occ.shape) if case.cost is None else case.cost
    weights = np.where(occ, np.inf, base).astype(np.float32)
    mcp_costs = np.where(occ, np.inf, base)

    def ours(h: str) -> Callable[[], tuple[float, int | None, str]]:
        def run() -> tuple[float, int | None, str]:
            res = astar_search(occ, s, t, heuristic=h, cell_cost=case.cost)
            return res.cost, res.expansions, ""

        return run

    def pya() -> tuple[float, int | None, str]:
        p = pyastar2d.astar_path(weights, s, t, allow_diagonal=True)
        cost = path_cost([tuple(x) for x in p.tolist()], cell_cost=case.cost)
        note = "its own cost model: time only (cost: its path priced by ours)"
        return cost, None, note

    def mcp() -> tuple[float, int | None, str]:
        m = MCP_Geometric(mcp_costs, fully_connected=True)
        cum, _ = m.find_costs([s], [t])
        m.traceback(t)
        return float(cum[t]), None, "Dijkstra, same costs (checks ours)"

    return {
        "ours, octile": ours("octile"),
        "ours, euclidean": ours("euclidean"),
        "pyastar2d (C++)": pya,
        "skimage MCP_Geometric": mcp,
    }


def bench(cases: list[Case], runs: int) -> dict[str, Row]:
    """Methods interleaved run by run, so load from other processes hits all alike."""
    rows: dict[str, Row] = {}
    for case in cases:
        fns = methods(case)
        ref = None
        for run_i in range(runs):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                cost, exp, note = fn()
                dt = time.perf_counter() - t0
                row = rows.setdefault(name, Row([], 0.0, 0, note))
                row.times.append(dt)
                if name == "ours, octile":
                    ref = cost
                elif name != "pyastar2d (C++)" and not math.isclose(cost, ref, rel_tol=1e-9):
                    raise SystemExit(f"{name} cost {cost} != ours {ref} on {case.name}")
                # Totals over the cases, for the per-query mean below.
                if run_i == 0:
                    row.cost += cost / len(cases)
                    row.expansions = None if exp is None else row.expansions + exp // len(cases)
    return rows


def first_call_seconds(fresh_cache: bool) -> float:
    """Seconds for import + warmup() in a new process (numba cache kept or emptied)."""
    code = (
        "import time; t = time.perf_counter(); from planning.astar import warmup; warmup(); "
        "print(time.perf_counter() - t)"
    )
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as tmp:
        if fresh_cache:
            env["NUMBA_CACHE_DIR"] = tmp
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            check=True,
        )
    return float(out.stdout.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs-small", type=int, default=30, help="timed runs per 175x145 map")
    ap.add_argument("--runs-large", type=int, default=7, help="timed runs per large grid")
    ap.add_argument("--maps", type=int, default=5, help="number of 175x145 street maps")
    ap.add_argument("--seed", type=int, default=0, help="seed for every generated map")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    compile_s = first_call_seconds(fresh_cache=True)
    cached_s = first_call_seconds(fresh_cache=False)
    warmup()

    urban = []
    for _ in range(args.maps):
        occ = urban_map(175, 145, rng)
        s, t = far_apart(occ)
        urban.append(Case("175x145 street map", occ, s, t))
    groups = [
        (
            f"175x145 street maps ({args.maps} maps, ~{np.mean([c.occ.mean() for c in urban]):.0%}"
            " occupied)",
            urban,
            args.runs_small,
        ),
        ("random 1024x1024, 25 %", [random_case(1024, rng)], args.runs_large),
        ("random 2048x2048, 25 %", [random_case(2048, rng)], args.runs_large),
        ("weighted 1024x1024, 25 % lethal", [weighted_case(1024, 0.25, rng)], args.runs_large),
        ("weighted 1024x1024, 2 % lethal", [weighted_case(1024, 0.02, rng)], args.runs_large),
    ]
    print("| map | method | median ms | min ms | x pyastar2d | path cost | expansions | note |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    for label, cases, runs in groups:
        rows = bench(cases, runs)
        base = statistics.median(rows["pyastar2d (C++)"].times)
        for name, row in rows.items():
            med = statistics.median(row.times)
            exp = "" if row.expansions is None else f"{row.expansions:,}"
            print(
                f"| {label} | {name} | {med * 1e3:.2f} | {min(row.times) * 1e3:.2f} | "
                f"{med / base:.2f} | {row.cost:.3f} | {exp} | {row.note} |"
            )
    print()
    print(
        f"First call in a fresh process (import + warmup): {compile_s:.2f} s compiling "
        f"(empty numba cache), {cached_s:.2f} s with the on-disk cache."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
