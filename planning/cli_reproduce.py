"""``imagine reproduce``: the method's whole evaluation on the held-out sequences, written as the
``## Reproduction`` section of a results file. See ``planning.results.run`` for what it does
and the output layout."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from perception.parallel import add_backend_arguments
from planning.probabilistic import DEFAULT_LAMBDAS

__all__ = ["register", "run_reproduce"]

# Options whose default --quick changes (the dest names of ReproConfig fields).
_QUICK_FIELDS = ("scenes", "trials", "train_scenes", "train_trials", "eval_pairs", "boot",
                 "stereo")


def _lambdas(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one lambda")
    return values


def _kinds(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in ("linear", "logodds", "hinge")]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(
            f"expected linear, logodds, hinge (comma-separated), got {text!r}")
    return kinds


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="The method's evaluation end to end (inpainting scores, Table 1 over many scenes, "
        "figures) written to a results Markdown section.",
        description=(
            "On the test sequences of a BEV pair folder (default 10; several = held-out "
            "worlds, the confidence intervals over the scenes of all of them): score the inpainting (mIoU in the "
            "mask, per-class IoU, obstacle accuracy) against nearest and majority fills; run "
            "the replanning study (the method's Table 1) on many scenes for the input, "
            "inpainted (trust-aware), argmax (the method's walls), nearest-fill and GT maps with bootstrap confidence "
            "intervals; draw the method's Figures 4 and 5; and, only when --docs FILE is given, "
            "replace the '## Reproduction' section of FILE. Resumable: finished scenes are read back from --out. "
            "Scenes run serially, on --jobs processes or as Ray tasks (--ray); the results do not "
            "depend on them."
        ),
    )
    p.add_argument("--data", required=True, metavar="DIR",
                   help="BEV pair folder made by 'imagine dataset' (DIR/XX/NNNNNN.npz); "
                   "--test-sequences are the test set, --lambda-sequences choose lambda.")
    p.add_argument("--test-sequences", default="10", metavar="SPEC",
                   help="Held-out test sequences, e.g. 10 (default) or 10-13 (several worlds: "
                   "--scenes is shared out between them).")
    p.add_argument("--lambda-sequences", default="00-09", metavar="SPEC",
                   help="Sequences whose scenes choose the trust cost model (default 00-09); "
                   "must not overlap --test-sequences.")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="Output folder: results.json, reproduction.md, img/, and the caches "
                   "that make a rerun skip finished work.")
    p.add_argument("--weights", default=None, metavar="W",
                   help="Inpainting weights (default inpaint.pt in $IMAGINE_WEIGHTS_DIR, else "
                   "weights/inpaint.pt).")
    # No default: a results file in the tree is rewritten only when someone names it, never as
    # a side effect of trying the command.
    p.add_argument("--docs", default=None, metavar="FILE",
                   help="Markdown file whose '## Reproduction' section is replaced in place "
                   "(figures go to FILE's folder/img/), e.g. docs/RESULTS.md. Default: none, "
                   "everything goes to --out only.")
    p.add_argument("--no-docs", action="store_true",
                   help="Write only into --out (the default now; kept for old scripts).")
    p.add_argument("--sk-root", metavar="ROOT",
                   help="SemanticKITTI root (sequences/XX/image_2, image_3), for the stereo study.")
    p.add_argument("--stereo", action=argparse.BooleanOptionalAction, default=None,
                   help="Run the stereo study (needs --sk-root; default on, off with --quick).")
    p.add_argument("--stereo-labels", choices=("segmenter", "oracle"), default="segmenter",
                   help="Per-pixel labels of the stereo study: the default segmenter "
                   "(weights/segmenter.pt or --seg-weights; default) or the data set's "
                   "semantic_2 ground truth (oracle, an upper bound).")
    p.add_argument("--stereo-geometry", choices=("auto", "on", "off"), default="auto",
                   help="Let the open3d ground model decide obstacle / free where the stereo "
                   "labels disagree: auto = with segmenter labels (default), on, off.")
    p.add_argument("--stereo-confidence", choices=("on", "off", "strict"), default="strict",
                   help="Which disparities of the stereo study become points, as "
                   "'imagine serve --stereo-confidence': on = left-right, depth-error, range and "
                   "edge checks, strict = also drop pixels the segmenter is unsure of (default, "
                   "the service's), off = keep every disparity.")
    p.add_argument("--stereo-mask", choices=("view", "hull"), default="view",
                   help="Which cells of a stereo BEV are imagined, as 'imagine serve "
                   "--stereo-mask': view = every unobserved cell of the camera's view "
                   "(default, the service's), hull = those inside the observed cells' hull "
                   "(the method's mask).")
    p.add_argument("--trials-on", choices=("all", "shared"), default="all",
                   help="Cells a scene's start and goal are drawn on: free on every column's "
                   "map (all, the method's; the network's argmax is one, so two networks get "
                   "other trials) or free on the baseline and the truth only (shared: every "
                   "network plans the same trials, runs compare paired; a goal inside a walls "
                   "column's imagined obstacle is that column's failure).")
    p.add_argument("--seg-weights", metavar="FILE",
                   help="Segmenter weights for the stereo study (default weights/segmenter.pt).")
    p.add_argument("--quick", action="store_true",
                   help="Reduced study for a smoke test: 3 scenes x 5 trials, 2 training scenes "
                   "x 3 trials for lambda, 8 pairs scored, no stereo (explicit options win).")
    add_backend_arguments(p, "scenes (stereo BEVs: whole sequences)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="Seed of the trials and the bootstrap (default 0).")
    p.add_argument("--scenes", type=int, default=None, metavar="N",
                   help="Test frames in the planning study, shared out between the test "
                   "sequences (default 30; --quick 3).")
    p.add_argument("--trials", type=int, default=None, metavar="N",
                   help="Trials per start mode and scene (default 50; --quick 5).")
    p.add_argument("--train-scenes", type=int, default=None, metavar="N",
                   help="Training frames for the lambda search (default 10; --quick 2).")
    p.add_argument("--train-trials", type=int, default=None, metavar="N",
                   help="Trials per start mode and training frame (default 20; --quick 3).")
    p.add_argument("--eval-pairs", type=int, default=None, metavar="N",
                   help="Test pairs scored for inpainting, evenly spread (default 0 = all; "
                   "--quick 8).")
    p.add_argument("--lambdas", type=_lambdas,
                   default=DEFAULT_LAMBDAS, metavar="L1,L2,...",
                   help="Lambdas searched for the trust-aware planner (ours): an imagined cell "
                   "costs 1 + lambda * p (default "
                   + ",".join(f"{x:g}" for x in DEFAULT_LAMBDAS) + ").")
    p.add_argument("--lambda", dest="lam", type=float, default=None, metavar="L",
                   help="Fix lambda instead of searching it on the training scenes.")
    p.add_argument("--cost", dest="cost_kinds", type=_kinds, default=("linear",),
                   metavar="K1,K2",
                   help="Cost forms searched with the lambdas: linear (1 + lambda * p), "
                   "logodds (1 + lambda * -log(1 - p)), hinge (1 + lambda * max(0, 2p - 1)); "
                   "several comma-separated (default linear).")
    p.add_argument("--lethal-p", type=float, default=None, metavar="P",
                   help="Also treat imagined cells with (calibrated) obstacle probability >= P "
                   "as walls (default: never; only observed obstacles are lethal).")
    p.add_argument("--planning-truth", choices=("voxel", "world"), default="voxel",
                   help="What the robot drives over: the voxel ground truth accumulated over "
                   "the sequence, unknown = free (default: the method's protocol, where "
                   "SemanticKITTI's voxel BEV was the truth), or the complete world-truth BEV "
                   "(stricter: obstacles outside the scan's hull count too).")
    p.add_argument("--plan-scale", type=int, default=1, choices=(1, 2), metavar="K",
                   help="Plan on the map grid (1: 0.2 m, default) or pooled by 2 (0.4 m, the "
                   "network's working grid); a coarse cell is occupied if any fine cell is.")
    p.add_argument("--sensor-range", type=float, default=30.0, metavar="CELLS",
                   help="Sensor radius in planning cells (default 30, the method's).")
    p.add_argument("--sense-every", type=int, default=2, metavar="N",
                   help="Full sense every N moves (default 2, the authors' code).")
    p.add_argument("--sigma", type=float, default=10.0, metavar="CELLS",
                   help="Fixed start: std of the Gaussian around the sensor cell (default 10).")
    p.add_argument("--boot", type=int, default=None, metavar="B",
                   help="Bootstrap resamples for the confidence intervals (default 2000; "
                   "--quick 500).")
    p.add_argument("--no-progress", action="store_true", help="No tqdm progress bars.")
    p.set_defaults(func=run_reproduce)


def run_reproduce(args: argparse.Namespace) -> int:
    # Imported here: torch and numba come with them, and ``imagine --help`` only registers.
    from perception.inpainting.infer import default_weights
    from perception.sequences import parse_sequences
    from planning.results.run import ReproConfig, reproduce, with_quick
    from planning.simulate import SimConfig

    if args.docs and args.no_docs:
        raise ValueError("--docs FILE and --no-docs contradict each other: give one")

    explicit = {k for k in _QUICK_FIELDS if getattr(args, k) is not None}
    given = {k: getattr(args, k) for k in explicit}
    cfg = ReproConfig(
        data=Path(args.data),
        out=Path(args.out),
        weights=Path(args.weights) if args.weights else default_weights(),
        docs=Path(args.docs) if args.docs else None,
        sk_root=Path(args.sk_root) if args.sk_root else None,
        stereo_labels=args.stereo_labels,
        stereo_geometry=args.stereo_geometry,
        stereo_confidence=args.stereo_confidence,
        stereo_mask=args.stereo_mask,
        trials_on=args.trials_on,
        seg_weights=Path(args.seg_weights) if args.seg_weights else None,
        test_sequences=tuple(parse_sequences(args.test_sequences, "--test-sequences")),
        lambda_sequences=tuple(parse_sequences(args.lambda_sequences, "--lambda-sequences")),
        jobs=args.jobs,
        ray=args.ray,
        seed=args.seed,
        lambdas=tuple(args.lambdas),
        lam=args.lam,
        cost_kinds=tuple(args.cost_kinds),
        lethal_p=args.lethal_p,
        plan_factor=args.plan_scale,
        planning_truth=args.planning_truth,
        sim=SimConfig(sensor_range=args.sensor_range, sense_every=args.sense_every),
        sigma=args.sigma,
        progress=not args.no_progress,
        command="imagine " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["reproduce"]
        else "imagine reproduce",
        **given,
    )
    if args.quick:
        cfg = with_quick(cfg, explicit)
    doc = reproduce(cfg)
    lid = doc["planning"]["lidar"]
    for row in lid["targets"]:
        state = {None: "n/a", True: "met", False: "missed"}[row["met"]]
        print(f"{row['target']}: {state}")
    where = "" if cfg.docs is None else f" and the '## Reproduction' section of {cfg.docs}"
    print(f"wrote {cfg.out}/results.json, reproduction.md, img/{where} "
          f"({doc['timing_s']['total']:.1f} s)", file=sys.stderr)
    return 0
