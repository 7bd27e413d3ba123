"""Planning headroom of a world preset: how much a perfect map saves over unknown = free.

For each preset and seed: generate the world, drive it, and on every ``--every``-th frame cast
one lidar scan, build the camera-view BEV (``scan_to_bev``, unknown = free: the baseline) and
the complete world-truth BEV, then run the replanning simulator with both start modes (the
study's trial sampling). A world where the truth barely beats the baseline cannot show what
inpainting is worth; the method's scene 150 had GT at about half the baseline's path steps.

    .venv/bin/python bench/world_headroom.py --presets suburb residential downtown --seeds 0

Prints one row per preset: frames, GT obstacle share, unknown share of the hull, and per start
mode the mean path steps (moves) of baseline and GT over trials reached by both, the GT's cut
and the baseline's replans.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._synth_scans import camera_scans  # noqa: E402
from perception.labels import OBSTACLE_TRAIN  # noqa: E402
from perception.synth.world import PRESETS, World, WorldConfig, with_overrides  # noqa: E402
from planning.simulate import SimConfig, simulate  # noqa: E402
from planning.trials import StartMode, common_free, sample_trials, sensor_cell  # noqa: E402


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["side_fence_prob=1.0", "hedge_height_m=1.5,2.5"]`` -> typed WorldConfig overrides."""
    fields = WorldConfig.__dataclass_fields__
    out: dict[str, object] = {}
    for item in items:
        key, _, text = item.partition("=")
        if key not in fields or not text:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with a WorldConfig field")
        vals = [float(v) for v in text.split(",")]
        out[key] = tuple(vals) if len(vals) > 1 else vals[0]
    return out


def scene_rows(
    config: WorldConfig, seed: int, frames: int, every: int, trials: int
) -> tuple[list[dict], float, float]:
    """Per-trial records of one world, its mean GT obstacle share and hull-unknown share."""
    world = World.generate(config, seed)
    poses = world.drive(frames, seed)
    sim = SimConfig()
    out: list[dict] = []
    obst, unk = [], []
    for f, bev, gt_cls in camera_scans(world, poses, range(0, frames, every), seed):
        base = OBSTACLE_TRAIN[bev.classes]
        gt = OBSTACLE_TRAIN[gt_cls]
        obst.append(gt.mean())
        unk.append(1.0 - (bev.classes > 0).sum() / max(1, (bev.mask | (bev.classes > 0)).sum()))
        free = common_free([base, gt])
        for mode in StartMode:
            ts = sample_trials(
                free, trials, mode, seed * 1000 + f, center=sensor_cell(free.shape), sigma=10.0
            )
            for t in ts.trials:
                rb = simulate(base, gt, t.start, t.goal, sim)
                rg = simulate(gt, gt, t.start, t.goal, sim)
                if rb.reached and rg.reached:
                    out.append(
                        {
                            "mode": mode.value,
                            "base": rb.moves,
                            "gt": rg.moves,
                            "replans": rb.replans,
                        }  # fmt: skip
                    )
    return out, float(np.mean(obst)), float(np.mean(unk))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=sorted(PRESETS), help="world presets")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="world seeds")
    ap.add_argument("--frames", type=int, default=400, help="drive length, 10 Hz frames")
    ap.add_argument("--every", type=int, default=40, help="scene every N frames")
    ap.add_argument("--trials", type=int, default=20, help="trials per start mode and scene")
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="WorldConfig overrides applied to every preset (ranges: a,b)",
    )
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    print("| preset | scenes | GT obstacle % | hull unknown % | fixed: base / GT steps, GT cut, "
          "base replans | random: base / GT steps, GT cut, base replans | s |")  # fmt: skip
    print("|---|---:|---:|---:|---|---|---:|")
    for name in args.presets:
        t0 = time.perf_counter()
        recs: list[dict] = []
        obst, unk = [], []
        for seed in args.seeds:
            r, o, u = scene_rows(
                with_overrides(PRESETS[name], **overrides),
                seed,
                args.frames,
                args.every,
                args.trials,
            )
            recs += r
            obst.append(o)
            unk.append(u)
        cells = []
        for mode in ("fixed", "random"):
            rs = [r for r in recs if r["mode"] == mode]
            b = np.mean([r["base"] for r in rs])
            g = np.mean([r["gt"] for r in rs])
            rp = np.mean([r["replans"] for r in rs])
            cells.append(f"{b:.1f} / {g:.1f}, {100 * (1 - g / b):.1f}%, {rp:.1f}")
        n_scenes = len(args.seeds) * len(range(0, args.frames, args.every))
        print(f"| {name} | {n_scenes} | {100 * np.mean(obst):.1f} | {100 * np.mean(unk):.1f} | "
              f"{cells[0]} | {cells[1]} | {time.perf_counter() - t0:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
