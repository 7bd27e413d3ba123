"""Per-stage cost of the camera path without client labels (segmenter -> SGBM -> points ->
BEV, with or without the open3d geometry stage -> inpaint -> plan), on the shipped stereo
sample (1242 x 375), through ``planning.pipeline.plan`` with the shipped weights; each with
the stereo confidence mask (``perception.stereo.confidence``: off, on, or strict, the default,
inside the "stereo" stage) and the stereo map's mask (the camera's view, the default, or the
hull).

    .venv/bin/python bench/camera_path.py [--runs 7] [--modes auto:strict:view ...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench/service.py would shadow the service package

from perception.grid import DEFAULT_GRID as G  # noqa: E402
from perception.inpainting.infer import Inpainter  # noqa: E402
from perception.io import read_calib  # noqa: E402
from perception.segmentation.segmenter import default_segmenter  # noqa: E402
from perception.stereo.confidence import confidence_mode  # noqa: E402
from perception.stereo.sgbm import SgbmConfig  # noqa: E402
from planning.pipeline import Models, PlanQuery, StereoInput, Timer, plan  # noqa: E402

SAMPLES = ROOT / "service" / "samples"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--modes", nargs="+", metavar="GEOMETRY:CONFIDENCE:MASK",
                    default=["off:off:hull", "off:on:hull", "on:off:hull", "on:on:hull",
                             "on:strict:view"],
                    help="geometry (on, off) : stereo confidence (off, on, strict) : stereo mask "
                    "(view, hull)")
    args = ap.parse_args()
    left = cv2.imread(str(SAMPLES / "left.png"))[:, :, ::-1].copy()
    right = cv2.imread(str(SAMPLES / "right.png"))[:, :, ::-1].copy()
    inp = StereoInput(left, right, None, read_calib(SAMPLES / "calib.txt"))
    inpainter = Inpainter.default(threads=1)
    seg = default_segmenter()
    print(f"stereo sample {left.shape[1]}x{left.shape[0]}, no client labels, goal 25,0, "
          f"median of {args.runs} runs after one warm-up")
    print("| geometry | stereo confidence | stereo mask | total ms | " + " | ".join(
        ("segmentation", "stereo", "points", "bev", "inpaint", "plan")) + " |")
    print("|---|---|---|---:|" + "---:|" * 6)
    for spec in args.modes:
        mode, conf, mask = spec.split(":")
        models = Models(inpainter=inpainter, inpainter_error=None, segmenter=seg,
                        segmenter_error=None, stereo=SgbmConfig(), stereo_error=None,
                        geometry=mode, stereo_confidence=confidence_mode(conf),
                        stereo_mask=mask)  # type: ignore[arg-type]
        totals: list[float] = []
        stages: dict[str, list[float]] = {}
        for i in range(args.runs + 1):
            timer = Timer()
            t0 = time.perf_counter()
            plan(inp, PlanQuery(goal=(25.0, 0.0)), models, G, timer)
            if i == 0:
                continue
            totals.append(1e3 * (time.perf_counter() - t0))
            for k, v in timer.ms.items():
                stages.setdefault(k, []).append(v)
        cells = [f"{statistics.median(stages.get(k, [0.0])):.0f}"
                 for k in ("segmentation", "stereo", "points", "bev", "inpaint", "plan")]
        print(f"| {mode} | {conf} | {mask} | {statistics.median(totals):.0f} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
