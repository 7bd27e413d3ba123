"""``imagine eval-stereo``: disparity, segmentation and BEV scores of the stereo path.

    imagine eval-stereo --data data/synth [--sequences 10] [--psmnet CKPT] [--max-frames N] \
        [--stereo-confidence on|off] [--label-prob P] [--geometry] [--out DIR]

Prints a Markdown table; with ``--out`` writes DIR/results.json and DIR/results.md
(``perception/stereo/evaluate.py`` defines every number).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from perception.cli_util import CliError, positive_int

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval-stereo",
        help="score SGBM/PSMNet disparity, the segmenter and stereo-built BEV maps",
        description="On synthetic sequences with ground-truth disparity/ and semantic_2/: "
        "disparity EPE and D1-all (SGBM, and PSMNet with --psmnet), segmentation mIoU of the "
        "segmenter, and BEV mIoU of stereo-built maps against the lidar-built map and the "
        "ground truths (voxel target, world truth), on each map's cells and on common cells.",
    )
    p.add_argument("--data", required=True, type=Path, help="data set root (sequences/XX/...)")
    p.add_argument("--sequences", default="10",
                   help="sequences to evaluate, e.g. 10 or 08-09 (default 10, the test sequence)")
    p.add_argument("--psmnet", type=Path, default=None,
                   help="PSMNet checkpoint to score beside SGBM (default: SGBM only)")
    p.add_argument("--psmnet-align-corners", choices=("true", "false"), default="true",
                   help="upsampling convention of the PSMNet file: true for the 2018 releases, "
                   "false for the 2021 one and models trained here (default true)")
    p.add_argument("--segmenter", type=Path, default=None,
                   help="DeepLabv3+ checkpoint (20-class or Cityscapes) instead of the shipped "
                   "weights/segmenter.pt")
    p.add_argument("--geometry", action="store_true",
                   help="also score the SGBM maps with the open3d ground model deciding "
                   "obstacle / free where the labels disagree (perception.geometry)")
    p.add_argument("--stereo-confidence", choices=("on", "off"), default="on",
                   help="keep only reliable disparity pixels in the SGBM/PSMNet maps: left-right "
                   "consistency, depth error, disparity edges (perception.stereo.confidence; "
                   "default on, as the service)")
    p.add_argument("--label-prob", type=float, default=0.0, metavar="P",
                   help="with --stereo-confidence on: also drop pixels whose segmenter "
                   "probability is below P in the segmenter maps (default 0 = off)")
    p.add_argument("--max-frames", type=positive_int, default=None,
                   help="at most this many frames per sequence, evenly spaced (default: all)")
    p.add_argument("--out", type=Path, default=None,
                   help="write results.json and results.md here (default: print only)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads for OpenCV and torch (default: their own)")
    p.add_argument("--device", default="cpu", help="torch device for the networks")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run_eval_stereo)


def run_eval_stereo(args: argparse.Namespace) -> int:
    import cv2
    import torch

    from perception.atomic import atomic_write_json, atomic_write_text
    from perception.segmentation.segmenter import Segmenter
    from perception.sequences import parse_sequences
    from perception.stereo.evaluate import evaluate_stereo, format_markdown
    from perception.stereo.psmnet import load_psmnet
    from perception.stereo.sgbm import SgbmConfig

    if not args.data.is_dir():
        raise CliError(f"--data {args.data}: no such directory")
    if not 0 <= args.label_prob <= 1:
        raise CliError(f"--label-prob must be in [0, 1], got {args.label_prob}")
    if args.label_prob > 0 and args.stereo_confidence == "off":
        raise CliError("--label-prob needs --stereo-confidence on")
    if args.threads:
        cv2.setNumThreads(args.threads)
        torch.set_num_threads(args.threads)
    sequences = parse_sequences(args.sequences)
    seg = (Segmenter.load(args.segmenter, device=args.device) if args.segmenter
           else Segmenter.default(args.device))
    psm = (load_psmnet(args.psmnet, align_corners=args.psmnet_align_corners == "true",
                       device=args.device) if args.psmnet else None)
    from perception.geometry import STEREO_DEFAULT_GEOMETRY
    from perception.stereo.confidence import StereoConfidence

    confidence = (StereoConfidence(min_label_prob=args.label_prob)
                  if args.stereo_confidence == "on" else None)
    ev = evaluate_stereo(args.data, sequences, seg, sgbm=SgbmConfig(), psmnet=psm,
                         max_frames=args.max_frames, progress=not args.no_progress,
                         geometry=STEREO_DEFAULT_GEOMETRY if args.geometry else None,
                         confidence=confidence)
    result = ev.to_dict()
    result["sequences"] = sequences
    result["segmenter"] = repr(seg)
    result["sgbm_config"] = {k: getattr(SgbmConfig(), k) for k in SgbmConfig.__dataclass_fields__}
    result["stereo_confidence"] = (None if confidence is None else
                                   {k: getattr(confidence, k)
                                    for k in StereoConfidence.__dataclass_fields__})
    command = "imagine " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
    md = format_markdown(result, command)
    print(md)
    if args.out:
        atomic_write_json(args.out / "results.json", result)
        atomic_write_text(args.out / "results.md", md)
        print(f"eval-stereo: wrote {args.out / 'results.json'} and results.md")
    return 0
