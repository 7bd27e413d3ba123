"""``imagine train``, ``imagine eval-inpaint``, ``imagine tune-fusion``, ``imagine calibrate`` and
``imagine inpaint``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from perception.cli_util import positive_int
from perception.inpainting.config import ARCHS
from perception.inpainting.resample import POOL_RULES
from perception.sequences import parse_sequences

__all__ = ["register"]


def _sequences(values: list[str], option: str) -> tuple[str, ...]:
    """``nargs="+"`` words in the shared spec syntax (``13 14``, ``13,14``, ``00-09``) ->
    sorted two-digit sequence names (``perception.sequences``)."""
    return tuple(parse_sequences(",".join(values), option=option))


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_train(subparsers)
    _register_eval(subparsers)
    _register_tune_fusion(subparsers)
    _register_calibrate(subparsers)
    _register_inpaint(subparsers)


def _register_train(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the inpainting network on BEV pairs (resumable)",
        description="Train a semantic inpainting network (--arch: the DeepFill v1 style "
        "two-stage net, a LaMa-style fast-Fourier-convolution net or a U-Net) on DIR/XX/*.npz "
        "pairs. Writes RUN_DIR/checkpoint.pt, RUN_DIR/inpaint.pt (best export) and log.csv. "
        "Data-parallel under torchrun (e.g. torchrun --standalone --nproc_per_node N "
        "$(which imagine) train ...: gloo on the CPU, NCCL with --device cuda; see "
        "docs/SCALE_OUT.md); a run resumes under any number of processes.",
    )
    p.add_argument(
        "--data", required=True, nargs="+",
        help="pair directories (DIR/XX/NNNNNN.npz); several are pooled, e.g. lidar pairs and "
        "stereo pairs (imagine stereo-pairs) of the same frames",
    )
    p.add_argument("--out", required=True, help="run directory for checkpoints and logs")
    p.add_argument("--epochs", type=positive_int, default=20, help="epochs in all (default 20)")
    p.add_argument(
        "--batch", type=positive_int, default=8,
        help="global batch size (default 8); under torchrun split over the processes, so it "
        "must be divisible by their number",
    )
    p.add_argument(
        "--size", type=positive_int, default=128,
        help="working grid rows; the pairs are majority-pooled to it (default 128: 256 -> 128)",
    )
    p.add_argument("--resume", action="store_true", help="continue RUN_DIR/checkpoint.pt exactly")
    p.add_argument(
        "--device", default="cpu",
        help="torch device: cpu or cuda (default cpu; under torchrun cuda means cuda:LOCAL_RANK)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of init, data order and masks")
    p.add_argument(
        "--checkpoint-minutes", type=float, default=10.0,
        help="write a checkpoint at least this often, in minutes (default 10)",
    )
    p.add_argument(
        "--max-steps", type=positive_int, default=None,
        help="stop (with a checkpoint) after this many optimiser steps in all",
    )
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument(
        "--threads", type=positive_int, default=None, help="torch threads (default: torch's)"
    )
    p.add_argument(
        "--val-sequences", nargs="+", required=True, metavar="XX",
        help="validation sequences, held out from training and used to pick the best epoch "
        "(required, no default: e.g. 13 14; not 10, the test sequence, or the test score "
        "chooses the model)",
    )
    p.add_argument(
        "--val-max", type=int, default=200, help="validation pairs at most (default 200)"
    )
    p.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate (default 2e-4)")
    p.add_argument(
        "--arch", choices=ARCHS, default=None,
        help="network: deepfill (default; DeepFill v1 style, coarse + contextual-attention "
        "refinement), lama (fast Fourier convolution residual blocks: image-wide receptive "
        "field, for large masks) or unet; with --init the file's architecture is used",
    )
    p.add_argument("--width", type=positive_int, default=32, help="base width (default 32)")
    p.add_argument(
        "--blocks", type=positive_int, default=6,
        help="lama: FFC residual blocks at the bottleneck (default 6)",
    )
    p.add_argument(
        "--downsamples", type=positive_int, default=2,
        help="lama: stride-2 steps to the bottleneck (default 2: 1/4 of the working grid)",
    )
    p.add_argument(
        "--global-ratio", type=float, default=0.75,
        help="lama: share of the bottleneck channels in the spectral branch (default 0.75)",
    )
    p.add_argument(
        "--levels", type=positive_int, default=5,
        help="unet: resolutions, the bottleneck at 1/2**(levels-1) of the grid (default 5)",
    )
    p.add_argument(
        "--refine-width", type=positive_int, default=None,
        help="base width of the refinement network (default: --width)",
    )
    p.add_argument("--no-attention", action="store_true", help="drop the contextual attention")
    p.add_argument(
        "--attn-hole-threshold", type=float, default=0.9,
        help="feature cells (4x4 cells) more unobserved than this are attention hole (0.9)",
    )
    p.add_argument(
        "--attn-source-max-hole", type=float, default=0.0,
        help="share of hole a source patch may contain (default 0: none, the paper's rule)",
    )
    p.add_argument(
        "--target", choices=("auto", "world", "voxel"), default="auto",
        help="training truth: target_world when present (auto), always it (world), or target",
    )
    p.add_argument("--known-weight", type=float, default=0.1, help="loss weight on known cells")
    p.add_argument(
        "--obstacle-weight", type=float, default=0.0,
        help="weight of an extra obstacle-vs-free BCE term on hole cells (default 0)",
    )
    p.add_argument("--adversarial", action="store_true", help="add the WGAN-GP global+local loss")
    p.add_argument("--adv-weight", type=float, default=0.01, help="adversarial loss weight")
    p.add_argument(
        "--bf16", action="store_true",
        help="bfloat16 autocast + channels_last: about 2x faster on CPUs with AMX/AVX512-BF16",
    )
    p.add_argument(
        "--init", default=None, metavar="CKPT",
        help="start from these weights (an export such as weights/inpaint.pt, or a training "
        "checkpoint); its network configuration replaces --width etc.; optimiser and class "
        "weights start fresh",
    )
    p.add_argument(
        "--pool", choices=POOL_RULES, default="obstacle",
        help="how map cells pool into working cells: obstacle (default: a block with any "
        "obstacle cell is an obstacle, so thin fences stay closed) or majority (session-1 "
        "models); kept with the weights",
    )
    p.add_argument(
        "--select", choices=("miou", "obstacle_iou"), default="miou",
        help="validation score that picks the exported best epoch (default miou)",
    )
    p.add_argument(
        "--prior", action="store_true",
        help="also feed the network the nearest-observed label and distance of every hole cell "
        "(20 extra input channels; with --init they start at zero weight)",
    )
    p.add_argument(
        "--lr-schedule", choices=("constant", "cosine"), default="constant",
        help="learning rate over the run: constant (default) or cosine from --lr to --lr-min",
    )
    p.add_argument("--lr-min", type=float, default=0.0, help="final learning rate of cosine")
    p.add_argument(
        "--grad-clip", type=float, default=0.0, help="max gradient norm (default 0: no clipping)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from perception.distributed import from_env
    from perception.inpainting.config import InpaintConfig
    from perception.inpainting.train import RunOptions, TrainConfig, train

    if args.init and args.arch:
        from perception.inpainting.checkpoint import load_export

        init_arch = load_export(args.init)[1].arch
        if init_arch != args.arch:
            raise ValueError(
                f"--arch {args.arch}: --init {args.init} is a {init_arch} network (the "
                f"architecture comes from --init; drop --arch or pick other weights)"
            )
    model = InpaintConfig(
        arch=args.arch or "deepfill", width=args.width, refine_width=args.refine_width,
        attention=not args.no_attention, attn_hole_threshold=args.attn_hole_threshold,
        attn_source_max_hole=args.attn_source_max_hole, pool=args.pool, prior=args.prior,
        downsamples=args.downsamples, blocks=args.blocks, global_ratio=args.global_ratio,
        levels=args.levels,
    )  # fmt: skip
    val = _sequences(args.val_sequences, "--val-sequences")
    cfg = TrainConfig(
        epochs=args.epochs, batch=args.batch, size=args.size, lr=args.lr, seed=args.seed,
        val_sequences=val, val_max=args.val_max, target=args.target,
        known_weight=args.known_weight, obstacle_weight=args.obstacle_weight,
        adversarial=args.adversarial, adv_weight=args.adv_weight, model=model,
        select=args.select, init=args.init, lr_schedule=args.lr_schedule, lr_min=args.lr_min,
        grad_clip=args.grad_clip,
    )  # fmt: skip
    if args.workers < 0:
        raise ValueError(f"--workers must be >= 0, got {args.workers}")
    run = RunOptions(
        device=args.device, workers=args.workers, checkpoint_minutes=args.checkpoint_minutes,
        max_steps=args.max_steps, threads=args.threads, progress=not args.no_progress,
        bf16=args.bf16,
    )  # fmt: skip
    result = train(args.data, args.out, cfg, run, resume=args.resume)
    if not from_env().is_main:
        return 0  # under torchrun rank 0 reports for all
    last = result["rows"][-1] if result["rows"] else {}
    print(
        f"trained to step {result['step']} (epoch {result['epoch']}); last val mIoU "
        f"{last.get('val_miou')}; run directory {args.out}"
    )
    return 0


def _register_eval(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval-inpaint",
        help="score the inpainting network against simple fills",
        description="mIoU inside the inpaint mask (the method's metric), per-class IoU, mIoU over "
        "all cells with truth and obstacle-vs-free scores, for the network and the nearest-label, "
        "majority-class and unknown-as-free fills on the same cells.",
    )
    p.add_argument("--data", required=True, help="pair directory (DIR/XX/NNNNNN.npz)")
    p.add_argument(
        "--weights", default=None,
        help="inpainting weights (default inpaint.pt in $IMAGINE_WEIGHTS_DIR, else weights/)",
    )
    p.add_argument("--sequences", nargs="+", default=["10"], help="sequences (default 10)")
    p.add_argument("--out", default=None, help="write results.json, results.md, examples.png here")
    p.add_argument(
        "--target", choices=("auto", "world", "voxel"), default="voxel",
        help="ground truth: the voxel target (default, the method's), target_world, or auto",
    )
    p.add_argument("--examples", type=int, default=6, help="example rows in examples.png")
    p.add_argument("--max-pairs", type=int, default=0, help="evaluate at most this many (0: all)")
    p.add_argument("--baselines-only", action="store_true", help="skip the network")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    p.add_argument(
        "--precision", choices=("fp32", "bf16"), default="fp32",
        help="network arithmetic: fp32 (default) or bfloat16 autocast (faster on AMX CPUs)",
    )
    p.add_argument(
        "--no-fusion", action="store_true",
        help="score the network without the fine-resolution fusion stored in the weights",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from perception.inpainting.data import find_pairs
    from perception.inpainting.evaluate import (
        default_fills,
        evaluate_pairs,
        results_markdown,
        write_results,
    )

    files = find_pairs(args.data, _sequences(args.sequences, "--sequences"))
    if not files:
        raise ValueError(f"{args.data}: no pairs in sequences {' '.join(args.sequences)}")
    if args.max_pairs > 0 and len(files) > args.max_pairs:
        idx = np.linspace(0, len(files) - 1, args.max_pairs).round().astype(int)
        files = [files[i] for i in np.unique(idx)]
    ours = None
    info: dict[str, str] = {}
    if not args.baselines_only:
        from perception.inpainting.infer import Inpainter

        inp = (
            Inpainter.load(args.weights, args.device, args.threads, args.precision)
            if args.weights
            else Inpainter.default(args.device, args.threads, args.precision)
        )
        if args.no_fusion:
            inp.fusion = None
        info = {
            "name": inp.name, "version": inp.version, "weights": str(args.weights or "default"),
            "fusion": "off" if inp.fusion is None else json.dumps(inp.fusion.to_dict()),
        }  # fmt: skip

        def ours(c: np.ndarray, m: np.ndarray) -> np.ndarray:
            return inp(c, m).classes

    results, rows = evaluate_pairs(
        files, default_fills(ours), args.target, args.examples, progress=not args.no_progress
    )
    results["model"] = info
    results["sequences"] = list(_sequences(args.sequences, "--sequences"))
    print(results_markdown(results))
    if args.out:
        write_results(args.out, results, rows)
        print(f"wrote {Path(args.out) / 'results.json'}")
    return 0


def _register_tune_fusion(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "tune-fusion",
        help="pick the fine-resolution fusion of the network with the nearest observation",
        description="Grid-search the blend of the network's probabilities with the nearest "
        "observed class (weight * exp(-distance / scale)) by mIoU inside the mask on validation "
        "pairs, and write a copy of the weights that carries it (Inpainter applies it).",
    )
    p.add_argument("--weights", required=True, help="inpainting weights (export or checkpoint)")
    p.add_argument("--data", required=True, help="pair directory (DIR/XX/NNNNNN.npz)")
    p.add_argument(
        "--sequences", nargs="+", required=True, help="validation sequences (never the test one)"
    )
    p.add_argument("--out", required=True, help="weights file to write (with the fusion)")
    p.add_argument(
        "--target", choices=("auto", "world", "voxel"), default="voxel",
        help="truth to score against (default voxel, the method's metric)",
    )
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_tune_fusion)


def _run_tune_fusion(args: argparse.Namespace) -> int:
    from perception.inpainting.checkpoint import load_export, save_export
    from perception.inpainting.data import find_pairs
    from perception.inpainting.fusion import tune_fusion
    from perception.inpainting.infer import Inpainter

    seqs = _sequences(args.sequences, "--sequences")
    files = find_pairs(args.data, seqs)
    if not files:
        raise ValueError(f"{args.data}: no pairs in sequences {' '.join(seqs)}")
    if Path(args.out).resolve() == Path(args.weights).resolve():
        raise ValueError("--out must differ from --weights (the input is left untouched)")
    inp = Inpainter.load(args.weights, threads=args.threads)
    fusion, rows = tune_fusion(files, inp, target=args.target, progress=not args.no_progress)
    print("| weight | scale (cells) | mIoU mask | obstacle acc | obstacle IoU |")
    print("|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: (r["weight"], r["scale_cells"])):
        print(
            f"| {r['weight']:.2f} | {r['scale_cells']:g} | {100 * r['miou_mask']:.2f} | "
            f"{100 * r['obstacle_acc']:.2f} | {100 * r['obstacle_iou']:.2f} |"
        )
    model, config, meta = load_export(args.weights)
    meta = {k: v for k, v in meta.items() if k != "fusion"}
    if fusion is not None:
        meta["fusion"] = {
            **fusion.to_dict(), "tuned_on": list(seqs), "target": args.target,
            "pairs": len(files),
        }  # fmt: skip
    save_export(args.out, model, config, meta)
    chosen = "none (the network alone is best)" if fusion is None else str(fusion.to_dict())
    print(f"fusion: {chosen}; wrote {args.out}")
    return 0


def _register_calibrate(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the obstacle probability (isotonic or Platt) on validation pairs",
        description="Fit a monotone map (isotonic regression, or Platt scaling p_cal = "
        "sigmoid(a * logit(p) + b)) of the imagined cells' obstacle "
        "probability on validation pairs, write it beside the weights (WEIGHTS.calibration."
        "json, with the weights' version; Inpainter.load applies it), and report reliability "
        "(ECE, diagram) before and after on "
        "the --eval folders (e.g. the test sequence of the lidar pairs and of stereo pairs).",
    )
    p.add_argument("--weights", required=True, help="inpainting weights (export)")
    p.add_argument("--data", required=True, help="pair directory (DIR/XX/NNNNNN.npz)")
    p.add_argument(
        "--sequences", nargs="+", required=True, help="validation sequences (never the test one)"
    )
    p.add_argument("--out", default=None,
                   help="calibration file to write (default WEIGHTS.calibration.json, which "
                   "Inpainter.load picks up)")
    p.add_argument(
        "--eval", nargs="+", default=[], metavar="NAME=DIR:SEQ",
        help="reliability reports, e.g. lidar=data/pairs2:10 stereo=runs/repro/stereo_pairs:10",
    )
    p.add_argument("--report", default=None, metavar="DIR",
                   help="folder for reliability.json and reliability_NAME.png")
    p.add_argument(
        "--target", choices=("world", "voxel"), default="voxel",
        help="truth the outcomes come from (default voxel, the method's metric)",
    )
    p.add_argument("--method", choices=("isotonic", "platt"), default="isotonic",
                   help="isotonic regression (default) or Platt scaling")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    p.add_argument("--seed", type=int, default=0, help="seed of the cell subsample")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_calibrate)


def _parse_eval(text: str) -> tuple[str, Path, tuple[str, ...]]:
    name, sep, rest = text.partition("=")
    folder, sep2, seqs = rest.rpartition(":")
    if not sep or not sep2 or not name or not folder:
        raise ValueError(f"--eval {text!r}: expected NAME=DIR:SEQ[,SEQ]")
    return name, Path(folder), _sequences([seqs], f"--eval {text!r}")


def _run_calibrate(args: argparse.Namespace) -> int:
    from perception.atomic import atomic_write_json
    from perception.inpainting.calibration import (
        collect_outcomes,
        fit_isotonic,
        fit_platt,
        reliability,
        reliability_png,
        sidecar_path,
    )
    from perception.inpainting.checkpoint import load_export
    from perception.inpainting.data import find_pairs
    from perception.inpainting.infer import Inpainter, _file_version
    from perception.inpainting.model import InpaintNet

    seqs = _sequences(args.sequences, "--sequences")
    evals = [_parse_eval(t) for t in args.eval]
    if "10" in seqs:
        raise ValueError("--sequences must not include the test sequence 10")
    files = find_pairs(args.data, seqs)
    if not files:
        raise ValueError(f"{args.data}: no pairs in sequences {' '.join(seqs)}")
    out = Path(args.out) if args.out else sidecar_path(args.weights)
    if out.resolve() == Path(args.weights).resolve():
        raise ValueError("--out must differ from --weights (the weights are left untouched)")
    side = sidecar_path(args.weights)
    if side.is_file() and side.resolve() != out.resolve():
        raise ValueError(f"{side} exists and would override the new calibration; remove it")
    model_, config_, meta_ = load_export(args.weights)
    assert isinstance(model_, InpaintNet)  # load_export builds an InpaintNet
    inp = Inpainter(model_, config_, meta_, version=_file_version(Path(args.weights)))
    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    inp.calibration = None  # fit on the raw probability
    progress = not args.no_progress
    p, y = collect_outcomes(files, inp, args.target, progress, seed=args.seed)
    cal = fit_platt(p, y, seed=args.seed) if args.method == "platt" else fit_isotonic(p, y)
    fit_rel = (reliability(p, y), reliability(cal.apply(p), y))
    print(f"{args.method} calibration on {len(files)} pairs ({p.size} cells); ECE {100 * fit_rel[0]['ece']:.2f} % -> {100 * fit_rel[1]['ece']:.2f} %")
    doc = {"format": "imagine-calibration/1", "weights_version": inp.version,
           "calibration": cal.to_dict(), "fitted_on": list(seqs), "target": args.target,
           "pairs": len(files), "cells": int(p.size),
           "ece_fit": {"raw": fit_rel[0]["ece"], "calibrated": fit_rel[1]["ece"]}}
    report: dict = {"calibration": doc, "weights": str(args.weights),
                    "fit": {"raw": fit_rel[0], "calibrated": fit_rel[1]}, "eval": {}}
    for name, folder, eseqs in evals:
        efiles = find_pairs(folder, eseqs)
        if not efiles:
            raise ValueError(f"--eval {name}: no pairs in {folder} sequences {' '.join(eseqs)}")
        ep, ey = collect_outcomes(efiles, inp, args.target, progress, seed=args.seed)
        raw, calibrated = reliability(ep, ey), reliability(cal.apply(ep), ey)
        report["eval"][name] = {"pairs": len(efiles), "sequences": list(eseqs),
                                "raw": raw, "calibrated": calibrated}
        print(f"{name}: {len(efiles)} pairs, {ep.size} cells: ECE "
              f"{100 * raw['ece']:.2f} % raw -> {100 * calibrated['ece']:.2f} % calibrated")
        if args.report:
            reliability_png({"raw": raw, "calibrated": calibrated},
                            Path(args.report) / f"reliability_{name}.png",
                            f"obstacle probability, {name} input, sequence {','.join(eseqs)}")
    if args.report:
        atomic_write_json(Path(args.report) / "reliability.json", report)
    atomic_write_json(out, doc)
    print(f"wrote {out}")
    return 0


def _register_inpaint(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "inpaint",
        help="complete a method-style BEV colour PNG",
        description="Read a BEV colour PNG (class colours, white = to inpaint, grey = outside the "
        "hull), complete it with the network and write the completed map as a colour PNG.",
    )
    p.add_argument("--input", required=True, help="input PNG")
    p.add_argument("--out", required=True, help="output PNG of the completed map")
    p.add_argument(
        "--weights", default=None,
        help="inpainting weights (default inpaint.pt in $IMAGINE_WEIGHTS_DIR, else weights/)",
    )
    p.add_argument(
        "--prob", default=None,
        help="also write the obstacle probability as a PNG (inferno colours, grey outside hull)",
    )
    p.add_argument(
        "--pool", type=positive_int, default=None,
        help="pooling factor to the network's resolution (default: the weights', 2 for 0.2 m)",
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    p.add_argument(
        "--precision", choices=("fp32", "bf16"), default="fp32",
        help="network arithmetic: fp32 (default) or bfloat16 autocast (faster on AMX CPUs)",
    )
    p.set_defaults(func=_run_inpaint)


def obstacle_png(prob: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1] (NaN = unknown) -> RGB (inferno colour map, grey for NaN)."""
    from perception.labels import UNKNOWN_RGB

    p = np.nan_to_num(prob, nan=0.0)
    grey = np.clip(np.round(p * 255), 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO)[:, :, ::-1].copy()
    rgb[np.isnan(prob)] = UNKNOWN_RGB
    return rgb


def _run_inpaint(args: argparse.Namespace) -> int:
    from perception.inpainting.infer import Inpainter
    from perception.render import read_bev_png, render_bev, write_png

    if not Path(args.input).is_file():
        raise FileNotFoundError(f"{args.input}: input PNG not found")
    classes, mask = read_bev_png(args.input)
    inp = (
        Inpainter.load(args.weights, args.device, args.threads, args.precision)
        if args.weights
        else Inpainter.default(args.device, args.threads, args.precision)
    )
    res = inp(classes, mask, pool_factor=args.pool)
    write_png(args.out, render_bev(res.classes))
    if args.prob:
        write_png(args.prob, obstacle_png(res.obstacle_prob))
    summary = {
        "cells_filled": int((mask & (classes == 0)).sum()),
        "model": inp.name,
        "version": inp.version,
        "out": str(args.out),
    }
    print(json.dumps(summary))
    return 0
