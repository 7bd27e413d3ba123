"""``imagine train-seg``: train the default segmenter on a data set's image_2 + semantic_2.

    imagine train-seg --data data/synth --out runs/seg [--sequences 00-09] [--val 10] \
        [--epochs 10] [--size 160x320] [--scale 0.5] [--resume] [--seed 0] [--threads 2]

Writes RUN/latest.pth (training checkpoint, resumable), RUN/log.csv, RUN/data.json (the
frames trained on), RUN/segmenter.pt (the small inference file, ``export_segmenter``) and,
when validation frames exist, RUN/metrics.json (mIoU per class on them).

Data-parallel under torchrun (``torchrun --standalone --nproc_per_node N $(which imagine)
train-seg ...``; docs/SCALE_OUT.md): ``--batch-size`` is the global batch, every process
trains (``perception.segmentation.train``), then rank 0 alone writes data.json, exports and
scores the validation frames.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from perception.atomic import atomic_write_json
from perception.cli_util import CliError, positive_int

__all__ = ["register", "parse_size"]


def parse_size(text: str) -> tuple[int, int]:
    """'192x384' -> (192, 384) (height, width in pixels)."""
    h, sep, w = text.lower().partition("x")
    if not sep or not h.strip().isdigit() or not w.strip().isdigit():
        raise argparse.ArgumentTypeError(f"expected HxW such as 192x384, got {text!r}")
    return int(h), int(w)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-seg",
        help="train the DeepLabv3+ MobileNetV2 segmenter on image_2 + semantic_2 (resumable)",
        description="Train DeepLabv3+ MobileNetV2 to predict SemanticKITTI train ids (20 "
        "classes, 0 = sky / nothing to map) from the left images of a data set root "
        "(sequences/XX/image_2 with semantic_2 raw-id PNGs, as `imagine synth` writes them). "
        "Writes RUN/latest.pth, RUN/log.csv, RUN/data.json, RUN/segmenter.pt and "
        "RUN/metrics.json.",
    )
    p.add_argument("--data", required=True, type=Path, help="data set root (sequences/XX/...)")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--sequences", default="00-09",
                   help="training sequences, e.g. 00-09 or 00,02 (default 00-09)")
    p.add_argument("--val", default="10",
                   help="validation sequences scored at the end, '' for none (default 10; "
                   "skipped with a note when they have no images yet)")
    p.add_argument("--max-val-frames", type=positive_int, default=None,
                   help="score at most this many validation frames (evenly spaced)")
    p.add_argument("--epochs", type=positive_int, default=10,
                   help="passes over the training images (default 10); an epoch is "
                   "ceil(images / batch) iterations")
    p.add_argument("--iters", type=positive_int, default=None,
                   help="total iterations instead of --epochs")
    p.add_argument("--size", type=parse_size, default=(160, 320), metavar="HxW",
                   help="random crop size in pixels of the scaled images (default 160x320)")
    p.add_argument("--scale", type=float, default=0.5,
                   help="resize factor of the images before cropping; the exported segmenter "
                   "runs at it (default 0.5: 1242x375 -> 621x188)")
    p.add_argument("--batch-size", type=positive_int, default=8, help="crops per iteration "
                   "(default 8; under torchrun the global batch, divisible by the processes)")
    p.add_argument("--optimizer", choices=("sgd", "adamw"), default="adamw",
                   help="sgd (momentum 0.9, the public recipe) or adamw (default: faster from "
                   "scratch on a small CPU budget)")
    p.add_argument("--lr", type=float, default=None,
                   help="initial learning rate, poly decay (default 1e-3 for adamw, 0.01 for sgd)")
    p.add_argument("--jitter", type=float, default=0.2,
                   help="photometric augmentation strength: gain 1 +- J, offset +- 100 J grey "
                   "levels (default 0.2; 0 = off)")
    p.add_argument("--randomize", action="store_true",
                   help="domain randomisation of every crop (exposure, white balance, contrast, "
                   "saturation, blur, noise, JPEG, vignetting), for real cameras")
    p.add_argument("--init", type=Path, default=None, metavar="W",
                   help="start from these weights (e.g. weights/segmenter.pt) instead of a "
                   "random init")
    p.add_argument("--save-every", type=positive_int, default=100,
                   help="checkpoint interval in iterations (default 100)")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN/latest.pth on the frames listed in RUN/data.json (the "
                   "same settings are required; --iters/--epochs may change)")
    p.add_argument("--seed", type=int, default=0, help="seed of init, crops, flips, jitter")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=run_train_seg)


def _even(items: list, n: int | None) -> list:
    if n is None or len(items) <= n:
        return items
    step = len(items) / n
    return [items[int(i * step)] for i in range(n)]


def run_train_seg(args: argparse.Namespace) -> int:
    from perception.distributed import from_env
    from perception.segmentation.evaluate import evaluate_segmenter, sequence_pairs
    from perception.segmentation.segmenter import Segmenter, export_segmenter
    from perception.segmentation.train import TrainConfig, train
    from perception.sequences import parse_sequences

    if not args.data.is_dir():
        raise CliError(f"--data {args.data}: no such directory")
    sequences = parse_sequences(args.sequences)
    val = parse_sequences(args.val, option="--val") if args.val.strip() else []
    if set(sequences) & set(val):
        raise CliError(f"--val {args.val} overlaps the training --sequences {args.sequences}")
    pairs = sequence_pairs(args.data, sequences)
    frames = [f"{img.parent.parent.name}/{img.stem}" for img, _ in pairs]
    ckpt = args.out / "latest.pth"
    data_json = args.out / "data.json"
    if ckpt.is_file() and not args.resume:
        raise CliError(f"{ckpt} exists: pass --resume to continue it, or choose another --out")
    if args.resume and data_json.is_file():
        # A run trains on the frames it started with, even if more have appeared since.
        before = json.loads(data_json.read_text())["frames"]
        by_name = dict(zip(frames, pairs, strict=True))
        lost = [f for f in before if f not in by_name]
        if lost:
            raise CliError(f"--resume: frame {lost[0]} of {data_json} is missing from --data "
                           f"({len(lost)} missing)")
        frames, pairs = before, [by_name[f] for f in before]
    iters = args.iters or args.epochs * math.ceil(len(pairs) / args.batch_size)
    cfg = TrainConfig(
        out=args.out, iters=iters, batch_size=args.batch_size, crop=args.size,
        lr=args.lr if args.lr is not None else (1e-3 if args.optimizer == "adamw" else 0.01),
        optimizer=args.optimizer,
        seed=args.seed, save_every=args.save_every, device=args.device,
        progress=not args.no_progress, scale=args.scale, ignore_none=False, jitter=args.jitter,
        threads=args.threads, randomize=args.randomize, init=args.init,
    )
    main = from_env().is_main  # under torchrun: rank 0 writes, exports and scores
    if main:
        atomic_write_json(data_json, {"data": str(args.data), "sequences": sequences,
                                      "n_images": len(pairs), "frames": frames})
        print(f"train-seg: {len(pairs)} images from sequences {', '.join(sequences)}, "
              f"{iters} iterations of {args.batch_size} crops {args.size[0]}x{args.size[1]} "
              f"at scale {args.scale:g}")
    train(cfg, pairs)
    if not main:
        return 0
    import torch

    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    out = export_segmenter(ckpt, args.out / "segmenter.pt", input_scale=args.scale,
                           name="deeplabv3plus-mobilenetv2-synth",
                           extra={"trained_on": sequences, "n_images": len(pairs),
                                  "iters": int(state["cur_itrs"]),
                                  "train_seconds": float(state.get("train_seconds", 0.0)),
                                  "crop": list(args.size), "batch_size": args.batch_size,
                                  "seed": args.seed, "optimizer": args.optimizer,
                                  "lr": cfg.lr, "scale": args.scale})
    print(f"train-seg: exported {out} ({out.stat().st_size / 1e6:.1f} MB)")
    if val:
        try:
            val_pairs = _even(sequence_pairs(args.data, val), args.max_val_frames)
        except ValueError as exc:
            print(f"train-seg: no validation ({exc})")
            return 0
        seg = Segmenter.load(out, device=args.device)
        scores = evaluate_segmenter(seg, val_pairs, progress=not args.no_progress)
        result = {"sequences": val, "frames": [f"{i.parent.parent.name}/{i.stem}"
                                               for i, _ in val_pairs], **scores.to_dict()}
        atomic_write_json(args.out / "metrics.json", result)
        print(f"train-seg: validation mIoU {100 * scores.miou:.1f} on {scores.n_images} "
              f"frames of {', '.join(val)}")
    return 0
