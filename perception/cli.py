"""``imagine dataset``: BEV training pairs (scan BEV, inpaint mask, voxel ground truth)."""

from __future__ import annotations

import argparse
from pathlib import Path

from perception.bev import BevConfig
from perception.dataset import build_dataset, grid_for_resolution, parse_sequences

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = BevConfig()
    p = subparsers.add_parser(
        "dataset",
        help="build BEV training pairs (.npz + PNG preview) from SemanticKITTI sequences",
        description=(
            "For every voxel frame (voxels/NNNNNN.label) write OUT/XX/NNNNNN.npz with the scan's "
            "semantic BEV (input), the inpaint mask and the voxel ground-truth BEV (target), plus "
            "a PNG preview, and OUT/summary.json. Existing pairs are skipped (resumable)."
        ),
    )
    p.add_argument(
        "--root", type=Path, required=True,
        help="SemanticKITTI root: the folder holding sequences/XX (or the sequences folder itself)",
    )  # fmt: skip
    p.add_argument(
        "--sequences", default="00-10",
        help="sequences to convert: a range, a list or both, e.g. 00-09, 10, 00,02 (default 00-10)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output folder for XX/NNNNNN.npz pairs")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="worker processes working on frames in parallel (default 1)",
    )
    p.add_argument(
        "--grid-res", type=float, default=0.2,
        help="BEV cell size in metres over the 51.2 x 51.2 m area (default 0.2: 256 x 256)",
    )  # fmt: skip
    p.add_argument(
        "--z-max", type=float, default=defaults.z_max,
        help=f"height ceiling in metres (velodyne frame): higher points/voxels are ignored "
        f"(default {defaults.z_max})",
    )  # fmt: skip
    p.add_argument(
        "--min-points", type=int, default=defaults.min_points,
        help=f"labelled points a scan cell needs to count as observed (default {defaults.min_points})",
    )  # fmt: skip
    p.add_argument("--no-preview", action="store_true", help="do not write the PNG previews")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    sequences = parse_sequences(args.sequences)
    grid = grid_for_resolution(args.grid_res)
    bev = BevConfig(z_max=args.z_max, min_points=args.min_points)
    summary = build_dataset(
        args.root,
        sequences,
        args.out,
        grid=grid,
        bev=bev,
        jobs=args.jobs,
        preview=not args.no_preview,
        progress=not args.quiet,
    )
    print(summary.format())
    print(f"summary: {args.out / 'summary.json'}")
    return 0
