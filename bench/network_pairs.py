"""Inpainting networks compared on the same planning trials: a paired planning study.

``imagine reproduce`` samples each scene's trials on the cells free on *every* column's map,
the network's own argmax included (the method's protocol), so two networks get different
trials and their rows can only be compared unpaired (intervals ~ +-10 points of the gap). Here
every network plans the same trials: per scene they are drawn (``planning.trials``, the study's
per-scene seed) on the cells free on the baseline's lethal grid and the truth, which do not
depend on the network, because the trust-aware planner walls only observed obstacles. Each
network runs the trust-aware planner with its own cost model (``NAME=WEIGHTS@KIND:LAMBDA``, e.g.
the one ``imagine reproduce`` chose on training scenes); the baseline (unknown = free) and GT
run the same trials.

Reported per start mode: every network's gap closed and path steps cut (means over scenes of
per-scene means over the trials every column reached), and for each pair of networks the
paired difference of the trust-aware path steps in percent of the baseline's, with a 95 %
bootstrap interval over scenes. Scenes: ``--scenes`` shared out between the test sequences as
in ``imagine reproduce`` (``select_per_sequence``); voxel truth (``target``); 0.2 m planning
cells, the simulator's defaults (sensor range 30 cells, sense every 2 moves).

    .venv/bin/python bench/network_pairs.py --data PAIRS --sequences 10 11 12 13 \\
        --net deepfill=weights/inpaint.pt@logodds:2 unet=RUN/unet.pt@linear:8
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _net(text: str) -> tuple[str, Path, str, float]:
    try:
        name, rest = text.split("=", 1)
        weights, cost = rest.rsplit("@", 1)
        kind, lam = cost.split(":")
        return name, Path(weights), kind, float(lam)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--net {text!r}: expected NAME=WEIGHTS@KIND:LAMBDA, e.g. a=weights/inpaint.pt@logodds:2"
        ) from None


def _boot(x: np.ndarray, rng: np.random.Generator, b: int = 4000) -> tuple[float, float]:
    means = x[rng.integers(0, len(x), (b, len(x)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="pair folder (imagine dataset)")
    ap.add_argument("--sequences", nargs="+", default=["10"], help="test sequences")
    ap.add_argument("--net", nargs="+", type=_net, required=True,
                    metavar="NAME=WEIGHTS@KIND:LAMBDA")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--trials", type=int, default=30, help="trials per start mode and scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    from perception.inpainting.data import load_pair
    from perception.inpainting.infer import Inpainter
    from planning.belief import TrustConfig
    from planning.grid import UnknownPolicy, obstacle_grid
    from planning.results.scenes import load_frames, select_per_sequence
    from planning.results.study import MODES, _trial_sets, scene_seed, trust_belief
    from planning.simulate import SimConfig, simulate
    from planning.trials import common_free

    names = [n for n, *_ in args.net]
    if len(set(names)) != len(names):
        raise SystemExit("--net names must differ")
    nets = {n: (Inpainter.load(w, threads=args.threads, runtime="onnx"), TrustConfig(lam, kind))
            for n, w, kind, lam in args.net}
    frames = select_per_sequence(load_frames(args.data, args.sequences), args.scenes)
    if not frames:
        raise SystemExit(f"no pairs for sequences {args.sequences} in {args.data}")
    sim = SimConfig()
    t0 = time.perf_counter()
    # per mode: scene -> {column: mean moves over the trials every column reached}
    rows: dict[str, list[dict[str, float]]] = {m.value: [] for m in MODES}
    for f in tqdm(frames, desc="scenes", unit="scene"):
        classes, mask, target = load_pair(f.path, "voxel")
        gt = obstacle_grid(target, UnknownPolicy.FREE)
        base = obstacle_grid(classes, UnknownPolicy.FREE)
        plans: dict[str, tuple[np.ndarray, np.ndarray | None]] = {"input": (base, None),
                                                                  "GT": (gt, None)}
        for n, (inp, trust) in nets.items():
            res = inp(classes, mask)
            lethal, cost = trust_belief(classes, res.classes, res.obstacle_prob, trust)
            if not np.array_equal(lethal, base):
                raise SystemExit(f"{f.key}: {n}'s lethal grid is not the baseline's")
            plans[n] = (lethal, cost)
        free = common_free([base, gt])
        for ts in _trial_sets(free, args.trials, scene_seed(args.seed, f.sequence, f.frame),
                              10.0):
            res_by = {c: [simulate(b, gt, t.start, t.goal, sim, cell_cost=cost)
                          for t in ts.trials] for c, (b, cost) in plans.items()}
            ok = np.all([[r.reached for r in rs] for rs in res_by.values()], axis=0)
            if ok.any():
                rows[ts.mode.value].append(
                    {c: float(np.mean([r.moves for r, k in zip(rs, ok, strict=True) if k]))
                     for c, rs in res_by.items()})
    rng = np.random.default_rng(args.seed)
    print(f"{len(frames)} scenes of {', '.join(args.sequences)} in {args.data}, {args.trials} "
          f"trials per start mode, trials drawn on cells free on the baseline and the truth; "
          f"{time.perf_counter() - t0:.0f} s")
    print("nets: " + ", ".join(f"{n} = {w} ({kind}:{lam:g})" for n, w, kind, lam in args.net))
    print()
    print("| start | scenes | column | path steps | steps cut vs baseline | gap closed |")
    print("|---|---:|---|---:|---:|---:|")
    for mode, rs in rows.items():
        b = np.array([r["input"] for r in rs])
        g = np.array([r["GT"] for r in rs])
        for c in ["input", *names, "GT"]:
            x = np.array([r[c] for r in rs])
            cut = (b - x) / b
            gap = (b - x).mean() / (b - g).mean()
            lo, hi = _boot(cut, rng)
            print(f"| {mode} | {len(rs)} | {c} | {x.mean():.1f} | {100 * cut.mean():.1f} % "
                  f"[{100 * lo:.1f}, {100 * hi:.1f}] | {100 * gap:.1f} % |")
    print()
    print("Paired: difference of the trust-aware path steps, in % of the baseline's (negative = "
          "the first network drives less), [95 % bootstrap over scenes]")
    print()
    print("| start | networks | difference |")
    print("|---|---|---:|")
    for mode, rs in rows.items():
        b = np.array([r["input"] for r in rs])
        for a, c in itertools.combinations(names, 2):
            d = (np.array([r[a] for r in rs]) - np.array([r[c] for r in rs])) / b
            lo, hi = _boot(d, rng)
            print(f"| {mode} | {a} - {c} | {100 * d.mean():+.2f} % [{100 * lo:+.2f}, "
                  f"{100 * hi:+.2f}] |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
