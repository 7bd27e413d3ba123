"""``imagine eval-planning``: the Table-1 planning study over named maps and the ground truth.

Decisions worth knowing:

* Belief maps' unknown cells follow ``--unknown`` (default free: the optimistic baseline). The
  ground truth's unknown cells are free: the GT has no observation there, and the robot can only
  be stopped by an obstacle somebody observed.
* Obstacle grids are built at full resolution, then pooled by ``--scale`` (a coarse cell is
  occupied if any fine cell is); the sensor cell and all trials live on the pooled grid.
* Trials are sampled on the cells free on every map (all belief maps and the GT); with
  ``--trials-file`` they are read from it when it exists (its trials win over ``--trials`` and
  ``--seed``) and written to it otherwise, so several runs compare on exactly the same pairs.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_json, atomic_write_text
from perception.render import render_bev, write_png
from planning.evaluate import markdown_table, run_study, safe_name, summarize, write_paths_png
from planning.grid import (
    UnknownPolicy,
    downsample_occupied,
    load_class_grid,
    obstacle_grid,
    scale_to_factor,
)
from planning.simulate import SimConfig
from planning.trials import (
    StartMode,
    TrialSet,
    check_trials_free,
    common_free,
    load_trials,
    sample_trials,
    save_trials,
    sensor_cell,
)

__all__ = ["register", "run_eval_planning", "parse_map_arg"]

GT_NAME = "GT"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval-planning",
        help="Replanning study (the method's Table 1) over BEV maps and their ground truth.",
        description=(
            "Simulate a robot that plans A* on each map, drives over the ground truth with a "
            "360-degree sensor and replans when its path is blocked; report path steps and "
            "replans as in the method's Table 1, and draw the driven paths."
        ),
    )
    p.add_argument(
        "--gt",
        metavar="FILE",
        help="Ground-truth BEV: a colour PNG (method convention) or an .npz/.npy class grid "
        "(.npz: FILE.npz:KEY picks an array; default key classes, then target, then input).",
    )
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="NAME=FILE",
        help="A belief map to evaluate, as NAME=FILE (same formats as --gt); repeat for several "
        "maps. Columns appear in this order, then GT.",
    )
    p.add_argument(
        "--demo",
        action="store_true",
        help="Use the built-in synthetic street scene (maps input and nearest-fill, and its GT) "
        "instead of --gt/--map.",
    )
    p.add_argument(
        "--trials", type=int, default=50, metavar="N", help="Trials per start mode (default 50)."
    )
    p.add_argument(
        "--start",
        choices=["fixed", "random", "both"],
        default="both",
        help="Start mode: fixed (Gaussian around the sensor cell, middle of the left edge), "
        "random (uniform), or both (default).",
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="S", help="Seed for sampling trials (default 0)."
    )
    p.add_argument(
        "--sigma",
        type=float,
        metavar="CELLS",
        default=10.0,
        help="Standard deviation of the fixed start around the sensor, in planning cells "
        "(default 10, the method's).",
    )
    p.add_argument(
        "--scale",
        type=float,
        metavar="S",
        default=1.0,
        help="Pool the obstacle grids before planning: a fraction 1/k (0.25 = 25%% of the size, "
        "the method's) or an integer factor k; a coarse cell is occupied if any fine cell is "
        "(default 1: plan on the map grid).",
    )
    p.add_argument(
        "--trials-file",
        metavar="FILE",
        help="JSON trials file: reused when it exists, written when it does not.",
    )
    p.add_argument(
        "--sensor-range",
        type=float,
        metavar="CELLS",
        default=30.0,
        help="Sensor radius in planning cells (default 30, the method's).",
    )
    p.add_argument(
        "--sense-every",
        type=int,
        metavar="N",
        default=2,
        help="Full 360-degree sense every N moves (default 2, as the authors' code; the 8 "
        "neighbours are sensed on every move).",
    )
    p.add_argument(
        "--step-budget",
        type=int,
        metavar="MOVES",
        default=None,
        help="Moves before a trial counts as failed (default 20 x (rows + cols)).",
    )
    p.add_argument(
        "--unknown",
        choices=[p.value for p in UnknownPolicy],
        default=UnknownPolicy.FREE.value,
        help="Unknown cells of the belief maps: free (optimistic baseline, default) or occupied. "
        "Unknown ground-truth cells are always free.",
    )
    p.add_argument("--no-progress", action="store_true", help="Do not show tqdm progress bars.")
    p.add_argument("--out", required=True, metavar="DIR", help="Output folder.")
    p.set_defaults(func=run_eval_planning)


def parse_map_arg(text: str) -> tuple[str, str]:
    """``NAME=FILE`` -> (name, file); ValueError with a one-line reason otherwise."""
    name, sep, file = text.partition("=")
    name = name.strip()
    if not sep or not name or not file:
        raise ValueError(f"--map '{text}': expected NAME=FILE (e.g. --map inpainted=out.png)")
    if not _NAME_RE.match(name):
        raise ValueError(
            f"--map '{text}': map name '{name}' may use letters, digits and _ . + - only"
        )
    if name == GT_NAME:
        raise ValueError(f"--map '{text}': the name {GT_NAME} is reserved for --gt")
    return name, file


def _load_inputs(args: argparse.Namespace) -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    """-> (belief class grids by name, GT class grid, a description for results.json)."""
    if args.demo:
        if args.gt or args.map:
            raise ValueError("--demo replaces --gt and --map; give one or the other")
        from planning.demo import make_demo

        scene = make_demo()
        return scene.maps(), scene.gt, {"demo": True, "scene": scene}
    if not args.gt:
        raise ValueError("--gt FILE is required (or --demo)")
    if not args.map:
        raise ValueError("at least one --map NAME=FILE is required (or --demo)")
    pairs = [parse_map_arg(m) for m in args.map]
    names = [n for n, _ in pairs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--map names must be unique; repeated: {', '.join(dup)}")
    gt, _ = load_class_grid(args.gt)
    maps: dict[str, np.ndarray] = {}
    for name, file in pairs:
        classes, _ = load_class_grid(file)
        if classes.shape != gt.shape:
            raise ValueError(
                f"map {name} ({file}) is {classes.shape[0]}x{classes.shape[1]} but the GT "
                f"({args.gt}) is {gt.shape[0]}x{gt.shape[1]}; all maps must have the same shape"
            )
        maps[name] = classes
    return maps, gt, {"demo": False, "gt": args.gt, "maps": dict(pairs)}


def _trial_sets(
    args: argparse.Namespace, modes: list[StartMode], free: np.ndarray
) -> dict[StartMode, TrialSet]:
    path = Path(args.trials_file) if args.trials_file else None
    sets: dict[StartMode, TrialSet] = {}
    if path is not None and path.exists():
        sets = load_trials(path)
    missing = [m for m in modes if m not in sets]
    for mode in missing:
        sets[mode] = sample_trials(
            free, args.trials, mode, args.seed, center=sensor_cell(free.shape), sigma=args.sigma
        )
    for mode in modes:
        try:
            check_trials_free(sets[mode], free)
        except ValueError as exc:
            where = f"{path}: " if path is not None and mode not in missing else ""
            raise ValueError(f"{where}{exc}") from None
    if path is not None and missing:
        save_trials(path, sets.values())
    return {m: sets[m] for m in modes}


def run_eval_planning(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    factor = scale_to_factor(args.scale)
    config = SimConfig(
        sensor_range=args.sensor_range,
        sense_every=args.sense_every,
        step_budget=args.step_budget,
    )
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    maps, gt_classes, source = _load_inputs(args)
    unknown = UnknownPolicy(args.unknown)
    beliefs = {
        name: downsample_occupied(obstacle_grid(c, unknown), factor) for name, c in maps.items()
    }
    gt = downsample_occupied(obstacle_grid(gt_classes, UnknownPolicy.FREE), factor)
    beliefs[GT_NAME] = gt
    free = common_free(beliefs.values())
    modes = [StartMode.FIXED, StartMode.RANDOM] if args.start == "both" else [StartMode(args.start)]
    sets = _trial_sets(args, modes, free)

    out.mkdir(parents=True, exist_ok=True)
    if source.get("demo"):
        scene = source.pop("scene")
        for name, classes in {**scene.maps(), "gt": scene.gt}.items():
            mask = scene.mask if name == "input" else None
            write_png(out / f"demo_{safe_name(name)}.png", render_bev(classes, mask))
    save_trials(out / "trials.json", sets.values())

    tables: list[str] = []
    doc: dict = {
        "source": source,
        "shape": list(gt.shape),
        "scale_factor": factor,
        "unknown": unknown.value,
        "gt_unknown": "free",
        "config": {
            "sensor_range": config.sensor_range,
            "sense_every": config.sense_every,
            "step_budget": config.budget_for(gt.shape),
            "corner_cutting": config.corner_cutting,
        },
        "path_steps_counted_as": "moves (the method's path steps = moves + 1)",
        "std": "population (ddof=0)",
        "modes": {},
    }
    # Driven paths go to their own compact file: one flat [r0, c0, r1, c1, ...] list per trial.
    paths: dict[str, dict[str, list[list[int]]]] = {}
    for mode, trials in sets.items():
        desc = f"{mode.value} start"
        results = run_study(beliefs, gt, trials, config, progress=not args.no_progress, desc=desc)
        summaries = {name: summarize(rs) for name, rs in results.items()}
        if mode is StartMode.FIXED:
            title = (
                f"Fixed start (Gaussian around sensor cell {trials.center}, sigma "
                f"{trials.sigma:g} cells), {len(trials)} trials"
            )
        else:
            title = f"Random start, {len(trials)} trials"
        tables.append(markdown_table(summaries, title))
        for name, rs in results.items():
            write_paths_png(
                out / f"paths_{mode.value}_{safe_name(name)}.png", beliefs[name], rs, trials
            )
        doc["modes"][mode.value] = {
            "summary": {name: s.to_dict() for name, s in summaries.items()},
            "trials": {
                name: [r.to_dict(with_cells=False) for r in rs] for name, rs in results.items()
            },
        }
        paths[mode.value] = {
            name: [np.asarray(r.path).ravel().tolist() for r in rs] for name, rs in results.items()
        }
    header = (
        f"Planning study: {gt.shape[0]}x{gt.shape[1]} planning grid (scale 1/{factor}), "
        f"sensor range {config.sensor_range:g} cells, sense every {config.sense_every} moves, "
        f"belief unknown = {unknown.value}, GT unknown = free, seed {args.seed}."
    )
    text = "\n".join([header, "", *tables])
    doc["seconds"] = round(time.perf_counter() - t0, 3)
    atomic_write_json(out / "results.json", doc)
    atomic_write_text(out / "paths.json", json.dumps(paths, separators=(",", ":")) + "\n")
    atomic_write_text(out / "table.md", text)
    sys.stdout.write(text)
    sys.stdout.flush()
    done = f"wrote results.json, paths.json, table.md, trials.json and path figures to {out}"
    print(f"{done} ({doc['seconds']:.1f} s)", file=sys.stderr)
    return 0
