"""``imagine eval-planning``: the Table-1 planning study over named maps and the ground truth.

Decisions worth knowing:

* With ``--observed FILE`` (and with ``--demo``, whose input map is the observation) every map
  is planned as a belief (``planning.belief``): cells the observation saw keep their state,
  observed obstacles are lethal, and every cell a map adds is imagined and costs ``1 + lambda *
  p`` (p its obstacle probability: the map file's ``obstacle_prob`` array when an .npz has one,
  else 1 for an obstacle class and 0 for a free one); ``--imagined walls`` plans them as walls
  (the method's rule).
* ``--robot-radius R`` plans for a disk robot: every map and the GT are inflated by R cells
  (configuration space), trials are sampled on cells free after inflation.
* Belief maps' unknown cells follow ``--unknown`` (default free: the optimistic baseline). The
  ground truth's unknown cells are free: the GT has no observation there, and the robot can only
  be stopped by an obstacle somebody observed.
* Obstacle grids are built at full resolution, then pooled by ``--scale`` (a coarse cell is
  occupied if any fine cell is); the sensor cell and all trials live on the pooled grid.
* ``--planner`` picks the simulated robot's planner (``planning.simulate.Planner``): A* (default,
  the method's), D* Lite (incremental across a trial's replans; same path costs as A*) or Theta*
  (any-angle, driven cell by cell). Theta* has no cell costs, so it refuses a run where a map is
  planned with imagined-cell costs (``--observed``/``--demo`` without ``--imagined walls``).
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
from perception.labels import OBSTACLE_TRAIN
from perception.render import render_bev, write_png
from planning.grid import (
    UnknownPolicy,
    downsample_occupied,
    load_class_grid,
    obstacle_grid,
    scale_to_factor,
)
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
# planning.simulate.Planner's values, spelled out so that building the parser does not import
# numba (a test checks they agree).
PLANNER_CHOICES = ("astar", "dstar", "theta")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval-planning",
        help="Replanning study (the method's Table 1) over BEV maps and their ground truth.",
        description=(
            "Simulate a robot that plans on each map (A* by default, see --planner), drives over "
            "the ground truth with a 360-degree sensor and replans when its path is blocked; "
            "report path steps and replans as in the method's Table 1, and draw the driven paths."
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
    p.add_argument(
        "--observed",
        metavar="FILE",
        help="The sensor's own map (same formats): its cells are observations, whatever a --map "
        "adds is imagined and planned as a cost (see --imagined). Default with --demo: its input.",
    )
    p.add_argument(
        "--imagined",
        choices=["cost", "walls"],
        default="cost",
        help="With --observed/--demo: imagined cells cost 1 + lambda * p (default, never walls) "
        "or are walls where their class is an obstacle (the method's rule).",
    )
    p.add_argument(
        "--lambda",
        dest="lam",
        type=float,
        default=8.0,
        metavar="L",
        help="Cost per unit of obstacle probability of an imagined cell (default 8).",
    )
    p.add_argument(
        "--robot-radius",
        type=float,
        default=0.0,
        metavar="CELLS",
        help="Disk robot radius in planning cells: maps and GT are inflated by it (default 0).",
    )
    p.add_argument(
        "--corner-cutting",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Allow diagonal moves past an obstacle's corner (default on, the method's).",
    )
    p.add_argument(
        "--planner",
        choices=PLANNER_CHOICES,
        default="astar",
        help="Planner of the simulated robot: astar (A* from scratch on every plan; default, the "
        "method's), dstar (D* Lite, incremental across a trial's replans, same path costs as "
        "A*) or theta (Theta*, any-angle paths driven cell by cell; obstacle grids only, so "
        "with --observed/--demo it needs --imagined walls).",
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


def _load_inputs(
    args: argparse.Namespace,
) -> tuple[dict[str, np.ndarray], np.ndarray, dict, np.ndarray | None, dict[str, np.ndarray]]:
    """-> (belief class grids by name, GT class grid, a description for results.json, the
    observed class grid or None, obstacle probabilities by map name where a file has them)."""
    if args.demo:
        if args.gt or args.map or args.observed:
            raise ValueError("--demo replaces --gt, --map and --observed; give one or the other")
        from planning.demo import make_demo

        scene = make_demo()
        demo_maps = scene.maps()
        source: dict = {"demo": True, "scene": scene}
        demo_probs: dict[str, np.ndarray] = {}
        inpainted = _demo_inpainted(scene.input, scene.mask)
        if isinstance(inpainted, str):
            source["inpainted"] = f"skipped: {inpainted}"
            print(f"eval-planning --demo: no inpainted map ({inpainted})", file=sys.stderr)
        else:
            classes, prob, version = inpainted
            demo_maps["inpainted"] = classes
            demo_probs["inpainted"] = prob
            source["inpainted"] = (
                f"the shipped inpainting weights (version {version}), run on the demo's "
                "0.23 m cells as if they were the 0.2 m cells they were trained on"
            )
        return demo_maps, scene.gt, source, demo_maps["input"], demo_probs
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
    probs: dict[str, np.ndarray] = {}
    for name, file in pairs:
        classes, _ = load_class_grid(file)
        if classes.shape != gt.shape:
            raise ValueError(
                f"map {name} ({file}) is {classes.shape[0]}x{classes.shape[1]} but the GT "
                f"({args.gt}) is {gt.shape[0]}x{gt.shape[1]}; all maps must have the same shape"
            )
        maps[name] = classes
        path = Path(file.split(".npz:")[0] + ".npz") if ".npz" in file else None
        if path is not None and path.is_file():
            with np.load(path, allow_pickle=False) as z:
                if "obstacle_prob" in z.files and z["obstacle_prob"].shape == gt.shape:
                    probs[name] = np.asarray(z["obstacle_prob"], np.float32)
    observed = None
    if args.observed:
        observed, _ = load_class_grid(args.observed)
        if observed.shape != gt.shape:
            raise ValueError(
                f"--observed {args.observed} is {observed.shape} but the GT is "
                f"{gt.shape}; all maps must have the same shape"
            )
    source = {"demo": False, "gt": args.gt, "maps": dict(pairs), "observed": args.observed}
    return maps, gt, source, observed, probs


def _demo_figure(name: str, classes: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """A demo map as a titled RGB figure (3x upscaled) with a legend of the classes it shows."""
    from perception.labels import INPAINT_RGB, TRAIN_NAMES, TRAIN_RGB, UNKNOWN_RGB
    from planning.evaluate import titled

    img = np.repeat(np.repeat(render_bev(classes, mask), 3, axis=0), 3, axis=1)
    present = [int(c) for c in np.unique(classes) if c > 0]
    legend: list[tuple[str, tuple[int, int, int]]] = []
    for c in present:
        r, g, b = (int(v) for v in TRAIN_RGB[c])
        legend.append((TRAIN_NAMES[c], (r, g, b)))
    if (classes == 0).any():
        legend.append(("unknown", UNKNOWN_RGB))
        if mask is not None and (mask & (classes == 0)).any():
            legend.append(("to inpaint", INPAINT_RGB))
    return titled(img, f"demo map: {name}", legend)


def _demo_inpainted(
    classes: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, str] | str:
    """The shipped inpainter on the demo's input -> (classes (H, W) uint8, obstacle probability
    (H, W) float32, weights version), or why it could not run (no torch, no weights)."""
    try:
        from perception.inpainting.infer import Inpainter

        inp = Inpainter.default()
    except (ImportError, FileNotFoundError, ValueError) as exc:
        return str(exc).splitlines()[0]
    res = inp(classes, mask)
    return res.classes, res.obstacle_prob, str(inp.version)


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
    # Imported here, not at the top: they pull numba and scipy, and ``imagine --help`` builds
    # this command's parser (``register``) without running it.
    from scipy import ndimage

    from perception.cli_util import CliError
    from planning.belief import CellSource, TrustConfig, cell_sources, disk, trust_costs
    from planning.evaluate import (
        markdown_table,
        run_study,
        safe_name,
        summarize,
        write_paths_png,
    )
    from planning.probabilistic import pool_cost
    from planning.simulate import PLANNER_NAMES, Planner, SimConfig

    t0 = time.perf_counter()
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    factor = scale_to_factor(args.scale)
    config = SimConfig(
        sensor_range=args.sensor_range,
        sense_every=args.sense_every,
        step_budget=args.step_budget,
        corner_cutting=args.corner_cutting,
        planner=Planner(args.planner),
    )
    planner_name = PLANNER_NAMES[config.planner]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    maps, gt_classes, source, observed, probs = _load_inputs(args)
    unknown = UnknownPolicy(args.unknown)
    trust = TrustConfig(lam=args.lam)
    if args.robot_radius < 0:
        raise ValueError(f"--robot-radius must be >= 0, got {args.robot_radius}")
    beliefs: dict[str, np.ndarray] = {}
    costs: dict[str, np.ndarray] = {}
    for name, c in maps.items():
        if observed is None or args.imagined == "walls" or np.array_equal(c, observed):
            beliefs[name] = downsample_occupied(obstacle_grid(c, unknown), factor)
            continue
        src = cell_sources(observed, c)
        p = probs.get(name, OBSTACLE_TRAIN[c].astype(np.float32))
        lethal, cost = trust_costs(src, p, trust)
        if unknown is UnknownPolicy.OCCUPIED:
            lethal |= src == CellSource.UNKNOWN
        beliefs[name], costs[name] = pool_cost(lethal, cost, factor)
    if costs and config.planner is Planner.THETA:
        raise CliError(
            f"--planner theta plans on obstacle grids only (Theta* has no cell costs), but "
            f"{', '.join(sorted(costs))} would be planned with imagined-cell costs: add "
            "--imagined walls, or use --planner astar or dstar"
        )
    gt = downsample_occupied(obstacle_grid(gt_classes, UnknownPolicy.FREE), factor)
    beliefs[GT_NAME] = gt
    if args.robot_radius > 0:
        # Configuration space of a disk robot: what its centre may not enter.
        foot = disk(args.robot_radius)
        beliefs = {k: ndimage.binary_dilation(v, structure=foot) for k, v in beliefs.items()}
        gt = beliefs[GT_NAME]
    free = common_free(beliefs.values())
    modes = [StartMode.FIXED, StartMode.RANDOM] if args.start == "both" else [StartMode(args.start)]
    sets = _trial_sets(args, modes, free)

    out.mkdir(parents=True, exist_ok=True)
    if source.get("demo"):
        scene = source.pop("scene")
        for name, classes in {**maps, "gt": scene.gt}.items():
            mask = scene.mask if name == "input" else None
            write_png(out / f"demo_{safe_name(name)}.png", _demo_figure(name, classes, mask))
    save_trials(out / "trials.json", sets.values())

    tables: list[str] = []
    doc: dict = {
        "source": source,
        "shape": list(gt.shape),
        "scale_factor": factor,
        "unknown": unknown.value,
        "gt_unknown": "free",
        "imagined": None if observed is None else args.imagined,
        "trust": {"lambda": args.lam, "maps": sorted(costs)},
        "robot_radius_cells": args.robot_radius,
        "config": {
            "sensor_range": config.sensor_range,
            "sense_every": config.sense_every,
            "step_budget": config.budget_for(gt.shape),
            "corner_cutting": config.corner_cutting,
            "planner": config.planner.value,
        },
        "path_steps_counted_as": "moves (the method's path steps = moves + 1)",
        "std": "population (ddof=0)",
        "modes": {},
    }
    # Driven paths go to their own compact file: one flat [r0, c0, r1, c1, ...] list per trial.
    paths: dict[str, dict[str, list[list[int]]]] = {}
    for mode, trials in sets.items():
        desc = f"{mode.value} start"
        results = run_study(
            beliefs, gt, trials, config, progress=not args.no_progress, desc=desc, costs=costs
        )
        summaries = {name: summarize(rs) for name, rs in results.items()}
        if mode is StartMode.FIXED:
            title = (
                f"Fixed start (Gaussian around sensor cell {trials.center}, sigma "
                f"{trials.sigma:g} cells), {len(trials)} trials"
            )
        else:
            title = f"Random start, {len(trials)} trials"
        tables.append(markdown_table(summaries, title, planner=planner_name))
        for name, rs in results.items():
            reached = sum(r.reached for r in rs)
            write_paths_png(
                out / f"paths_{mode.value}_{safe_name(name)}.png", beliefs[name], rs, trials,
                title=f"{name}: {desc}, {reached}/{len(rs)} trials reached ({planner_name})",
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
        f"belief unknown = {unknown.value}, GT unknown = free, seed {args.seed}"
        + (
            f"; imagined cells of {', '.join(sorted(costs))} cost 1 + {args.lam:g} * p (only "
            "observed obstacles are walls)"
            if costs
            else ""
        )
        + (f"; robot radius {args.robot_radius:g} cells" if args.robot_radius > 0 else "")
        + (f"; planner {planner_name}" if config.planner is not Planner.ASTAR else "")
        + "."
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
