"""Benchmark the planning study (Table 1) on the built-in demo scene.

    .venv/bin/python bench/planning_study.py [--trials 50] [--repeats 3] [--seed 0]

Times the full study (trials x 2 start modes x 3 maps: input, nearest-fill, GT at 175 x 145),
one full 30-cell sense step and one simulated trial, after compiling the kernels. Prints a
Markdown table (median and best over repeats).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planning.astar import warmup  # noqa: E402
from planning.demo import make_demo  # noqa: E402
from planning.evaluate import run_study  # noqa: E402
from planning.grid import UnknownPolicy, obstacle_grid  # noqa: E402
from planning.simulate import SimConfig, sense, sensor_rays, simulate  # noqa: E402
from planning.trials import StartMode, common_free, sample_trials  # noqa: E402


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t = time.perf_counter()
    warmup()
    scene = make_demo()
    beliefs = {n: obstacle_grid(c, UnknownPolicy.FREE) for n, c in scene.maps().items()}
    gt = obstacle_grid(scene.gt, UnknownPolicy.FREE)
    beliefs["GT"] = gt
    sense(gt, gt.copy(), scene.sensor, 30.0)
    setup = time.perf_counter() - t

    free = common_free(beliefs.values())
    sets = [sample_trials(free, args.trials, m, args.seed) for m in StartMode]
    config = SimConfig()
    rows: list[tuple[str, list[float], str]] = []  # (what, seconds per call, display unit)

    demo_t = _timed(make_demo, args.repeats)
    rows.append(("make_demo (175 x 145, rays cached)", demo_t, "ms"))
    study_t = _timed(
        lambda: [run_study(beliefs, gt, s, config, progress=False) for s in sets], args.repeats
    )
    n_trials = sum(len(s) for s in sets) * len(beliefs)
    rows.append((f"full study ({n_trials} simulated trials)", study_t, "s"))

    results = [run_study(beliefs, gt, s, config, progress=False) for s in sets]
    moves = sum(r.moves for res in results for rs in res.values() for r in rs)
    replans = sum(r.replans for res in results for rs in res.values() for r in rs)

    belief = np.zeros_like(gt)
    cell = (int(scene.sensor[0]), 40)
    sense_t = _timed(lambda: [sense(gt, belief, cell, 30.0) for _ in range(1000)], args.repeats)
    rows.append(("one full sense step, R = 30", [x / 1000 for x in sense_t], "us"))
    t0 = sets[0].trials[0]
    inp = beliefs["input"]
    sim_t = _timed(
        lambda: [simulate(inp, gt, t0.start, t0.goal, config) for _ in range(20)], args.repeats
    )
    rows.append(("one input-map trial (fixed start, trial 0)", [x / 20 for x in sim_t], "ms"))

    dr, _, length = sensor_rays(30.0)
    print(f"machine: {platform.machine()}, {platform.python_version()}, numpy {np.__version__}")
    print(f"setup (compile/load kernels, first demo): {setup:.2f} s")
    print(f"rays for R = 30: {len(length)} rays, {int(length.sum())} cell lookups per sense")
    print(f"study totals: {moves} moves, {replans} replans")
    print()
    print("| what | median | best | unit |")
    print("|---|---:|---:|---|")
    for name, ts, unit in rows:
        scale = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
        print(f"| {name} | {np.median(ts) * scale:.3f} | {min(ts) * scale:.3f} | {unit} |")


if __name__ == "__main__":
    main()
