"""Replanning benchmark: D* Lite against A* replanning from scratch on the same beliefs.

    .venv/bin/python bench/replan.py [--trials 10] [--seed 0] [--sizes 175x145 256x256]

A robot drives from near one corner of an urban-like ground-truth map (`urban_map`: a jittered
road grid, building blocks split by alleys, some of them dead ends, courtyards, parked cars,
poles, a few road closures) to near the opposite corner. Its belief starts as "unknown = free"
(all free). The loop mimics `planning.simulate.simulate` (and uses its sensor, `sense`): sense
(the 30-cell 360-degree sensor every 2nd move, the 8 neighbours otherwise), and when a cell of
the remaining path turned occupied, replan; the robot drives A*'s path. At every plan both
planners see the same belief and robot cell: A* searches from scratch, D* Lite gets the cells
changed since its last plan (`update_belief`) and replans; the two costs must agree (checked).
Times include each planner's own input handling (D* Lite's belief diff and repair, A*'s grid
padding). Numba compile time is excluded (warm-up first).

Planners: A* from scratch, D* Lite with its default key order ("deep": A*'s tie-break) and with
the paper's keys. Prints per map size: the first plan, then per-replan expansions and
milliseconds (median and total over all replans of all drives), as a Markdown table. Each plan
is timed --reps times and the fastest kept (D* Lite on copies of its state).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning.astar import astar_search  # noqa: E402
from planning.astar import warmup as astar_warmup  # noqa: E402
from planning.dstar_lite import DStarLite  # noqa: E402
from planning.dstar_lite import warmup as dstar_warmup  # noqa: E402
from planning.simulate import sense  # noqa: E402

Cell = tuple[int, int]
SENSOR_RANGE = 30.0
SENSE_EVERY = 2


def _bands(n: int, rng: np.random.Generator, road: tuple[int, int], block: tuple[int, int]):
    """Split [0, n) into alternating (start, stop) road and block intervals."""
    roads, blocks = [], []
    x = int(rng.integers(0, road[1]))
    while x < n:
        w = int(rng.integers(*road))
        roads.append((x, min(n, x + w)))
        x += w
        d = int(rng.integers(*block))
        if x < n:
            blocks.append((x, min(n, x + d)))
        x += d
    return roads, blocks


def urban_map(rows: int, cols: int, rng: np.random.Generator) -> np.ndarray:
    """An urban-like obstacle map (rows, cols) bool, True = obstacle; cells of ~0.2-0.3 m.

    Roads 8-14 cells wide between blocks 24-60 cells deep. A block is a sidewalk ring (1-2
    cells) around buildings; half the blocks are cut by alleys 2-4 cells wide, and an alley
    may stop inside the block (a dead end an optimistic planner walks into). Some blocks hold a
    courtyard with one gate. Parked cars (2 x 4-6 cells) line the roads, poles stand on the
    sidewalks, and about one road segment in five is closed by a barrier.
    """
    occ = np.zeros((rows, cols), dtype=bool)
    road_r, block_r = _bands(rows, rng, (8, 15), (24, 61))
    road_c, block_c = _bands(cols, rng, (8, 15), (24, 61))
    for r0, r1 in block_r:
        for c0, c1 in block_c:
            m = int(rng.integers(1, 3))
            br0, br1, bc0, bc1 = r0 + m, r1 - m, c0 + m, c1 - m
            if br1 - br0 < 4 or bc1 - bc0 < 4:
                continue
            occ[br0:br1, bc0:bc1] = True
            if rng.random() < 0.3 and br1 - br0 > 14 and bc1 - bc0 > 14:
                # Courtyard with a single gate on a random side.
                occ[br0 + 4 : br1 - 4, bc0 + 4 : bc1 - 4] = False
                mid_r, mid_c = (br0 + br1) // 2, (bc0 + bc1) // 2
                side = int(rng.integers(4))
                if side == 0:
                    occ[br0 : br0 + 4, mid_c - 1 : mid_c + 2] = False
                elif side == 1:
                    occ[br1 - 4 : br1, mid_c - 1 : mid_c + 2] = False
                elif side == 2:
                    occ[mid_r - 1 : mid_r + 2, bc0 : bc0 + 4] = False
                else:
                    occ[mid_r - 1 : mid_r + 2, bc1 - 4 : bc1] = False
            for _ in range(int(rng.integers(0, 3))):
                w = int(rng.integers(2, 5))
                dead_end = rng.random() < 0.5
                if rng.random() < 0.5:  # alley along the rows, cutting the block's columns
                    a = int(rng.integers(br0 + 3, max(br0 + 4, br1 - 3 - w)))
                    stop = bc0 + (bc1 - bc0) * 2 // 3 if dead_end else bc1
                    occ[a : a + w, bc0:stop] = False
                else:
                    a = int(rng.integers(bc0 + 3, max(bc0 + 4, bc1 - 3 - w)))
                    stop = br0 + (br1 - br0) * 2 // 3 if dead_end else br1
                    occ[br0:stop, a : a + w] = False
            # Poles on the sidewalk ring.
            for _ in range(int(rng.integers(0, 4))):
                if rng.random() < 0.5:
                    occ[int(rng.choice([r0, r1 - 1])), int(rng.integers(c0, c1))] = True
                else:
                    occ[int(rng.integers(r0, r1)), int(rng.choice([c0, c1 - 1]))] = True
    # Parked cars along the road edges.
    n_cars = int(rows * cols / 900)
    for _ in range(n_cars):
        horizontal = rng.random() < 0.5
        bands = road_r if horizontal else road_c
        if not bands:
            continue
        lo, hi = bands[int(rng.integers(len(bands)))]
        edge = lo + 1 if rng.random() < 0.5 else hi - 3
        length = int(rng.integers(4, 7))
        along = int(rng.integers(0, (cols if horizontal else rows) - length))
        if horizontal:
            occ[edge : edge + 2, along : along + length] = True
        else:
            occ[along : along + length, edge : edge + 2] = True
    # Road closures: a barrier across a road and its sidewalks, between two blocks.
    for bands, other in ((road_r, block_c), (road_c, block_r)):
        n = rows if bands is road_r else cols
        for lo, hi in bands:
            lo, hi = max(0, lo - 3), min(n, hi + 3)
            for o0, o1 in other:
                if o1 - o0 >= 8 and rng.random() < 0.2:
                    at = int(rng.integers(o0 + 3, o1 - 3))
                    if bands is road_r:
                        occ[lo:hi, at] = True
                    else:
                        occ[at, lo:hi] = True
    return occ


def far_apart(occ: np.ndarray) -> tuple[Cell, Cell]:
    """Free cells of the largest 8-connected free region nearest the top-left and bottom-right
    corners."""
    labels, n = ndimage.label(~occ, structure=np.ones((3, 3)))
    if n == 0:
        raise ValueError("map has no free cell")
    biggest = 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    cells = np.argwhere(labels == biggest)
    rows, cols = occ.shape
    a = cells[np.argmin(cells[:, 0] + cells[:, 1])]
    b = cells[np.argmin((rows - 1 - cells[:, 0]) + (cols - 1 - cells[:, 1]))]
    return (int(a[0]), int(a[1])), (int(b[0]), int(b[1]))


@dataclass
class Log:
    """Per-plan numbers of one planner: index 0 is the first plan, the rest are replans."""

    expansions: list[int] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)


PLANNERS = ("A*", "D* Lite", "D* Lite (paper keys)")


def drive(
    gt: np.ndarray, start: Cell, goal: Cell, budget: int, reps: int
) -> tuple[dict[str, Log], int, bool]:
    """One drive; returns (log per planner, moves, reached).

    Each plan is timed ``reps`` times and the fastest kept (the machine is shared); D* Lite is
    timed on copies of its state, so every repetition does the same work.
    """
    belief = np.zeros_like(gt)
    logs = {name: Log() for name in PLANNERS}
    pos = start
    sense(gt, belief, pos, SENSOR_RANGE)
    planners = {
        "D* Lite": DStarLite(belief, goal, keys="deep"),
        "D* Lite (paper keys)": DStarLite(belief, goal, keys="paper"),
    }

    def plan_both() -> list[Cell] | None:
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            ref = astar_search(belief, pos, goal)
            best = min(best, time.perf_counter() - t0)
        logs["A*"].expansions.append(ref.expansions)
        logs["A*"].ms.append(1e3 * best)
        for name, planner in planners.items():
            best = np.inf
            for _ in range(reps):
                trial = planner.copy()
                t0 = time.perf_counter()
                trial.update_belief(belief)
                got = trial.search(pos)
                best = min(best, time.perf_counter() - t0)
            planners[name] = trial
            logs[name].expansions.append(got.expansions)
            logs[name].ms.append(1e3 * best)
            if (ref.path is None) != (got.path is None) or (
                ref.path is not None and abs(ref.cost - got.cost) > 1e-9 * max(1.0, ref.cost)
            ):
                raise AssertionError(f"{name} cost {got.cost} != A* cost {ref.cost} at {pos}")
        return ref.path

    path = plan_both()
    moves = 0
    idx = 0
    while path is not None and pos != goal and moves < budget:
        full = moves % SENSE_EVERY == 0
        flips = sense(gt, belief, pos, SENSOR_RANGE, full=full)
        if flips:
            rest = np.asarray(path[idx + 1 :])
            if len(rest) and belief[rest[:, 0], rest[:, 1]].any():
                path = plan_both()
                idx = 0
                if path is None:
                    break
        idx += 1
        pos = path[idx]
        moves += 1
    return logs, moves, pos == goal


def summarize(name: str, drives: list[dict[str, Log]]) -> list[str]:
    """Markdown rows: first plan (median over drives), replans (median and total)."""
    med = statistics.median
    out = []
    first = {p: [d[p].expansions[0] for d in drives] for p in PLANNERS}
    first_ms = {p: [d[p].ms[0] for d in drives] for p in PLANNERS}
    cells = " | ".join(f"{med(first[p]):,.0f} | {med(first_ms[p]):.2f}" for p in PLANNERS)
    out.append(f"| {name} | first plan, median of {len(drives)} | {cells} |")
    rep = {p: [x for d in drives for x in d[p].expansions[1:]] for p in PLANNERS}
    rep_ms = {p: [x for d in drives for x in d[p].ms[1:]] for p in PLANNERS}
    n = len(rep["A*"])
    if n == 0:
        return out
    cells = " | ".join(f"{med(rep[p]):,.0f} | {med(rep_ms[p]):.3f}" for p in PLANNERS)
    out.append(f"| {name} | replan, median of {n} | {cells} |")
    cells = " | ".join(f"{sum(rep[p]):,} | {sum(rep_ms[p]):.1f}" for p in PLANNERS)
    out.append(f"| {name} | replans, total | {cells} |")
    for p in PLANNERS[1:]:
        r = np.array([d / a for a, d in zip(rep["A*"], rep[p], strict=True) if a > 0])
        t = np.array(rep_ms[p]) / np.array(rep_ms["A*"])
        out.append(
            f"| {name} | {p} / A* per replan: expansions, ms (median; p10-p90) | "
            f"{np.median(r):.3f} ({np.percentile(r, 10):.3f}-{np.percentile(r, 90):.3f}) | | "
            f"{np.median(t):.2f} ({np.percentile(t, 10):.2f}-{np.percentile(t, 90):.2f}) | | | |"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=10, help="maps (drives) per size")
    ap.add_argument("--seed", type=int, default=0, help="seed of the map generator")
    ap.add_argument("--sizes", nargs="+", default=["175x145", "256x256"], help="ROWSxCOLS maps")
    ap.add_argument("--reps", type=int, default=3, help="timings per plan (fastest kept)")
    args = ap.parse_args()
    astar_warmup()
    dstar_warmup()
    rng = np.random.default_rng(args.seed)
    head = " | ".join(f"{p} expansions | {p} ms" for p in PLANNERS)
    table = [f"| map | plans | {head} |", "|---|---|" + "---|" * (2 * len(PLANNERS))]
    for size in args.sizes:
        rows, cols = (int(x) for x in size.lower().split("x"))
        logs = []
        drive_stats = []
        for _ in range(args.trials):
            gt = urban_map(rows, cols, rng)
            start, goal = far_apart(gt)
            log, moves, reached = drive(gt, start, goal, 20 * (rows + cols), args.reps)
            logs.append(log)
            drive_stats.append((moves, len(log["A*"].ms) - 1, reached))
        table += summarize(f"{rows}x{cols}", logs)
        moves = [m for m, _, _ in drive_stats]
        replans = [r for _, r, _ in drive_stats]
        print(
            f"{size}: {args.trials} drives, moves median {statistics.median(moves)}, replans "
            f"median {statistics.median(replans)} (total {sum(replans)}), reached "
            f"{sum(r for *_, r in drive_stats)}/{args.trials}",
            file=sys.stderr,
        )
    print(f"machine: {platform.machine()} {platform.python_version()}, seed {args.seed}")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
