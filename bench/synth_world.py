"""Benchmark of the procedural world: generation time, triangle count, truth-BEV speed and the
class mix of truth BEVs along a drive, per preset.

    .venv/bin/python bench/synth_world.py --size 500 --seeds 0 1
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from perception.grid import DEFAULT_GRID
from perception.labels import TRAIN_NAMES
from perception.synth.world import PRESETS, World


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=float, default=500.0, help="world side, metres")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="world seeds")
    ap.add_argument("--frames", type=int, default=2000, help="drive length (frames of 1 m)")
    args = ap.parse_args()
    print("| preset | seed | generate s | triangles | ground tris | drive s | truth_bev ms | class shares % (truth BEVs every 20 m) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in sorted(PRESETS):
        for seed in args.seeds:
            t0 = time.perf_counter()
            w = World.generate(name, seed, args.size)
            t1 = time.perf_counter()
            poses = w.drive(args.frames, seed)
            t2 = time.perf_counter()
            hist = np.zeros(20)
            sel = poses[::20]
            t3 = time.perf_counter()
            for p in sel:
                hist += np.bincount(w.truth_bev(p, DEFAULT_GRID).ravel(), minlength=20)
            t4 = time.perf_counter()
            sh = hist / hist[1:].sum()
            order = np.argsort(-sh[1:]) + 1
            mix = ", ".join(f"{TRAIN_NAMES[i]} {100 * sh[i]:.1f}" for i in order if sh[i] >= 0.005)
            print(f"| {name} | {seed} | {t1 - t0:.1f} | {w.mesh.n_triangles} | "
                  f"{w.stats['n_ground_triangles']} | {t2 - t1:.2f} | "
                  f"{1000 * (t4 - t3) / len(sel):.1f} | {mix} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
