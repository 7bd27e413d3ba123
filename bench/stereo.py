"""Benchmark the stereo / segmentation stages at KITTI size (1242 x 375) and print a table.

    .venv/bin/python bench/stereo.py [--threads 2] [--runs 5] [--skip-psmnet] [--device cpu]

Models run with random weights (timing does not depend on the values). The image pair is a
procedural texture with a ground-plane-like disparity field, so SGBM does realistic work.
Targets: SGBM <= 300 ms on 2 cores; DeepLabv3+ and PSMNet are reported without a target.
The last stereo row is the whole stereo -> BEV path of ``perception.pipeline.stereo_to_bev``
(SGBM with the default config, the shipped segmenter, disparity -> points, BEV + hull).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.io import Calib  # noqa: E402
from perception.pipeline import stereo_to_bev  # noqa: E402
from perception.segmentation.deeplab import build_deeplabv3plus, segment  # noqa: E402
from perception.segmentation.segmenter import Segmenter  # noqa: E402
from perception.stereo.points import disparity_to_points  # noqa: E402
from perception.stereo.psmnet import PSMNet, psmnet_disparity  # noqa: E402
from perception.stereo.sgbm import SgbmConfig, sgbm_disparity, sgbm_raw  # noqa: E402

W, H = 1242, 375
FX, CX, CY = 721.5377, 609.5593, 172.854  # sequence 03 (1242 x 375)


def make_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left/right uint8 RGB and the true disparity: d grows linearly below the horizon
    (a road), constant above (a facade at ~20 m)."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (H // 4 + 1, W // 4 + 1, 3)).astype(np.float32)
    tex = cv2.resize(coarse, (W + 200, H), interpolation=cv2.INTER_CUBIC)
    tex = np.clip(tex + rng.uniform(-30, 30, tex.shape), 0, 255).astype(np.float32)
    left = tex[:, :W]
    rows = np.arange(H, dtype=np.float32)[:, None]
    disp = np.where(rows > CY + 10, (rows - CY) * 383.0 / (FX * 1.65), 19.0)
    disp = np.broadcast_to(disp, (H, W)).astype(np.float32)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    right = cv2.remap(tex, xs + disp, ys, cv2.INTER_LINEAR)  # x_r = x_l - d
    return left.astype(np.uint8), right.astype(np.uint8), disp


def calib() -> Calib:
    k = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1.0]])
    p = lambda tx: np.hstack([k, [[tx], [0], [0]]])  # noqa: E731
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]], float)
    return Calib(P0=p(0.0), P1=p(-387.5744), P2=p(44.85728), P3=p(-339.5242), Tr=tr)


def timed(fn: Callable[[], object], runs: int, warmup: int = 1) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1000, min(ts) * 1000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="CPU threads for OpenCV and torch")
    ap.add_argument("--runs", type=int, default=5, help="timed runs for the fast stages")
    ap.add_argument("--skip-psmnet", action="store_true", help="skip the (slow) PSMNet run")
    ap.add_argument("--device", default="cpu", help="torch device for the networks")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    left, right, true = make_pair()
    rows: list[tuple[str, str, str, str]] = []

    cfg = SgbmConfig()
    disp = sgbm_disparity(left, right, cfg)
    valid = np.isfinite(disp)
    err = float(np.median(np.abs(disp - true)[valid]))
    med, best = timed(lambda: sgbm_disparity(left, right, cfg), args.runs)
    rows.append(("SGBM + LR check (default config)", f"{med:.0f}", f"{best:.0f}",
                 f"valid {valid.mean():.1%}, median err {err:.2f} px; target <= 300 ms"))
    med, best = timed(lambda: sgbm_raw(left, right, cfg), args.runs)
    rows.append(("SGBM one pass (no LR check)", f"{med:.0f}", f"{best:.0f}", ""))
    c = calib()
    med, best = timed(lambda: disparity_to_points(disp, c), args.runs)
    n = len(disparity_to_points(disp, c)[1])
    rows.append(("disparity_to_points", f"{med:.1f}", f"{best:.1f}", f"{n} points <= 35 m"))

    torch.manual_seed(0)
    mnv2 = build_deeplabv3plus("mobilenet", 19, 16).to(dev).eval()
    med, best = timed(lambda: segment(mnv2, left), max(1, args.runs // 2))
    rows.append(("DeepLabv3+ MobileNetV2 OS16", f"{med:.0f}", f"{best:.0f}", "19 classes"))
    r101 = build_deeplabv3plus("resnet101", 19, 16).to(dev).eval()
    med, best = timed(lambda: segment(r101, left), 1)
    rows.append(("DeepLabv3+ ResNet-101 OS16", f"{med:.0f}", f"{best:.0f}", "1 run"))

    # The full stereo -> BEV path as the service runs it: SGBM, the default segmenter,
    # disparity -> points, camera filter + binning + hull (perception.pipeline).
    try:
        seg = Segmenter.default(args.device)
        seg_note = f"weights/segmenter.pt, input scale {seg.input_scale:g}"
    except FileNotFoundError:
        torch.manual_seed(0)
        seg = Segmenter(build_deeplabv3plus("mobilenet", 20, 16).to(dev), input_scale=0.25)
        seg_note = "weights/segmenter.pt missing: random weights, input scale 0.25"
    med, best = timed(lambda: seg(left), args.runs)
    rows.append(("default segmenter (DeepLabv3+ MobileNetV2)", f"{med:.0f}", f"{best:.0f}",
                 seg_note))
    med, best = timed(lambda: stereo_to_bev(left, right, c, disparity=cfg, labels=seg),
                      args.runs)
    n_cells = int(stereo_to_bev(left, right, c, disparity=cfg, labels=seg).observed.sum())
    rows.append(("stereo -> BEV pipeline (SGBM + segmenter + points + BEV)", f"{med:.0f}",
                 f"{best:.0f}", f"perception.pipeline.stereo_to_bev, {n_cells} cells observed"))

    if not args.skip_psmnet:
        net = PSMNet(192, align_corners=True).to(dev).eval()
        med, best = timed(lambda: psmnet_disparity(net, left, right), 1, warmup=0)
        rows.append(("PSMNet maxdisp 192 (padded 384x1248)", f"{med:.0f}", f"{best:.0f}",
                     "1 run, no warm-up"))

    print(f"# stereo bench: {W}x{H}, {args.threads} threads, device {dev}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs visible, "
          f"torch {torch.__version__}, OpenCV {cv2.__version__}")
    print("| stage | median ms | best ms | note |")
    print("|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
