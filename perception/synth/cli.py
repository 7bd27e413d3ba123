"""``imagine synth``: write a synthetic SemanticKITTI-format data set (see docs/DATA.md)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from perception.parallel import add_backend_arguments

__all__ = ["register", "run_synth"]

# The writer's defaults, spelled out here because ``perception.synth.writer`` pulls open3d and
# numba and ``imagine --help`` builds this parser without generating anything. A test
# (tests/perception/synth/test_writer.py) checks they equal SynthConfig()'s and PRESET_NAMES.
PRESET_NAMES: tuple[str, ...] = ("suburb", "downtown", "residential", "rural", "village", "town")
MIXED_NAMES: tuple[str, ...] = ("mixed", "mixed-v2")
DEFAULT_FRAMES_PER_SEQUENCE = 480
DEFAULT_PRESET = "mixed"
DEFAULT_SEED = 0
DEFAULT_STEREO = True
DEFAULT_AZIMUTH_STEPS = 2048
# World v3.1 (session 9): beams that meet vegetation return from inside it (docs/DATA.md,
# *Porous foliage*) in the world-v3 presets; the v2 presets keep solid crowns so their stored
# worlds regenerate unchanged.
V3_PRESETS: tuple[str, ...] = ("rural", "village", "town", "mixed")
V3_POROUS_FOLIAGE_M = 1.0


def default_porous_foliage(preset: str) -> float:
    """``--porous-foliage`` when it is not given: 1.0 m for the world-v3 presets, else 0."""
    return V3_POROUS_FOLIAGE_M if preset in V3_PRESETS else 0.0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic data set in the SemanticKITTI layout",
        description=(
            "Generate procedural urban worlds, drive a simulated HDL-64E lidar and KITTI-like "
            "stereo rig through them and write DIR/sequences/XX in the SemanticKITTI layout "
            "(scans, labels, voxels, images, calib, poses, times) plus the world-truth BEV. "
            "Resumable: finished frames are skipped. Deterministic for --seed; the files do not "
            "depend on --jobs or --ray."
        ),
    )
    p.add_argument(
        "--out", required=True, type=Path, help="data set root; sequences go to OUT/sequences/XX"
    )
    p.add_argument(
        "--sequences", default="00-10",
        help="sequence numbers, e.g. 00-10 (default) or 0,3,5-7; 00-09 train, 10 is the test sequence",
    )  # fmt: skip
    p.add_argument(
        "--frames-per-sequence", type=int, default=DEFAULT_FRAMES_PER_SEQUENCE,
        help=f"frames (10 Hz scans) per sequence; a voxel frame every 5th (default {DEFAULT_FRAMES_PER_SEQUENCE})",
    )  # fmt: skip
    p.add_argument(
        "--preset", default=DEFAULT_PRESET, choices=[*PRESET_NAMES, *MIXED_NAMES],
        help="world style; mixed (default, world v3) cycles rural, village, town over the "
        "sequences; mixed-v2 cycles downtown, suburb, residential and makes 10 a suburb",
    )  # fmt: skip
    p.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        help="random seed (default 0); same seed, same data",
    )
    p.add_argument(
        "--stereo", action=argparse.BooleanOptionalAction, default=DEFAULT_STEREO,
        help="render the stereo pair, disparity and semantic image on voxel frames (default on)",
    )  # fmt: skip
    p.add_argument(
        "--azimuth-steps", type=int, default=DEFAULT_AZIMUTH_STEPS,
        help=f"lidar firings per laser per turn (default {DEFAULT_AZIMUTH_STEPS}; the HDL-64E has ~2048)",
    )  # fmt: skip
    p.add_argument(
        "--porous-foliage", type=float, default=None, metavar="M",
        help="mean depth (m) inside vegetation at which a lidar beam that meets it returns "
        f"(default {V3_POROUS_FOLIAGE_M:g} for the world-v3 presets, world v3.1; 0 for the v2 "
        "presets: solid crowns)",
    )  # fmt: skip
    add_backend_arguments(
        p, "sequences (frame ranges of them when there are fewer sequences than workers)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_synth)


def run_synth(args: argparse.Namespace) -> int:
    from perception.parallel import backend_for
    from perception.sequences import parse_sequence_numbers
    from perception.synth.writer import SynthConfig, generate

    seqs = parse_sequence_numbers(args.sequences)
    backend = backend_for(args.jobs, args.ray)
    if args.azimuth_steps < 16:
        raise ValueError(f"--azimuth-steps must be >= 16, got {args.azimuth_steps}")
    porous = (default_porous_foliage(args.preset) if args.porous_foliage is None
              else args.porous_foliage)
    if not porous >= 0:
        raise ValueError(f"--porous-foliage must be >= 0 metres, got {args.porous_foliage}")
    if args.out.exists() and not args.out.is_dir():
        raise NotADirectoryError(f"--out {args.out} exists and is not a folder")
    cfg = SynthConfig(
        frames_per_sequence=args.frames_per_sequence,
        preset=args.preset,
        seed=args.seed,
        stereo=args.stereo,
        lidar=dataclasses.replace(SynthConfig().lidar, azimuth_steps=args.azimuth_steps,
                                  porous_vegetation_m=porous),
    )
    reports = generate(args.out, cfg, seqs, show_progress=not args.quiet, backend=backend)
    for r in reports:
        print(
            f"sequence {r.sequence:02d} ({r.preset}): {r.frames} frames; written this run: "
            f"{r.scans_written} scans, {r.voxel_frames_written} voxel frames, "
            f"{r.stereo_written} stereo pairs, {r.bev_written} truth BEVs ({r.seconds:.0f} s)"
        )
    return 0
