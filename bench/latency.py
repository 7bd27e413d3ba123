"""Per-stage latency of a lidar, a BEV and a stereo request, in process (no HTTP).

Each request is what one ``POST /plan`` worker does (``service.request``): decode the uploads,
run ``planning.pipeline.plan`` (segmentation, stereo, points, BEV, inpaint, plan) and encode
the JSON response; every stage is timed by the pipeline's own ``Timer``. Inputs: the shipped
samples (``service/samples``: lidar wedge scan + labels, BEV PNG, stereo pair 1242 x 375 with
its labels image; stereo runs SGBM). Weights: the shipped ``weights/inpaint.pt``.

For each torch thread count (``--threads``) and inference runtime (``--runtimes``: torch
eager fp32, ``bf16`` = torch bf16 autocast, ``onnx`` = ONNX Runtime, ``compile`` =
torch.compile) it prints one table row
per (request, stage) with p50 / p95 over ``--repeats`` runs after ``--warmup`` runs, and the
inpainting network alone on the 256 x 256 map. All rows come from one process, side by side.

    .venv/bin/python bench/latency.py [--repeats 30] [--threads 1 2] [--runtimes torch onnx]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

STAGES = ("decode", "segmentation", "stereo", "points", "fusion", "bev", "inpaint", "plan",
          "encode", "total")


def _jobs() -> dict[str, object]:
    from planning.pipeline import PlanQuery
    from service.request import PlanJob, Upload

    s = ROOT / "service" / "samples"

    def up(field: str, name: str) -> Upload:
        return Upload(field, (s / name).read_bytes())

    q = PlanQuery(goal=(30.0, 0.0))
    return {
        "lidar": PlanJob(files={"scan": up("scan", "scan.bin"), "labels": up("labels", "scan.label"),
                                "calib": up("calib", "calib.txt")}, query=q),
        "bev": PlanJob(files={"bev": up("bev", "bev.png")}, query=q),
        "stereo": PlanJob(files={"left": up("left", "left.png"), "right": up("right", "right.png"),
                                 "labels": up("labels", "left_labels.png"),
                                 "calib": up("calib", "calib.txt")}, query=q),
    }


def _one(job, models, grid) -> dict[str, float]:
    """One request's stage timings in ms (as ``service.request.run_job`` does it)."""
    from planning.pipeline import Timer, plan
    from service.request import decode_input
    from service.schemas import build_response

    t0 = time.perf_counter()
    timer = Timer()
    notes: list[str] = []
    with timer("decode"):
        inp, source = decode_input(job, grid, notes)
    out = plan(inp, job.query, models, grid, timer, notes)
    out.calib_source = source
    with timer("encode"):
        build_response(out, job.include, None).model_dump_json()
    timer.ms["total"] = (time.perf_counter() - t0) * 1e3
    return timer.ms


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--runtimes", nargs="+", default=["torch", "bf16", "onnx"],
                    choices=["torch", "bf16", "onnx", "compile"])
    ap.add_argument("--requests", nargs="+", default=["lidar", "bev", "stereo"])
    args = ap.parse_args()

    import torch

    from perception.grid import DEFAULT_GRID
    from perception.inpainting.infer import Inpainter
    from perception.render import decode_bev
    from perception.stereo.sgbm import SgbmConfig
    from planning.astar import warmup
    from planning.pipeline import Models

    warmup()
    jobs = {k: v for k, v in _jobs().items() if k in args.requests}
    import cv2

    bev = cv2.imread(str(ROOT / "service" / "samples" / "bev.png"))[:, :, ::-1]
    classes, mask = decode_bev(np.ascontiguousarray(bev))
    print(f"torch {torch.__version__}; {args.repeats} runs after {args.warmup} warm-up runs; "
          "ms per stage, p50 / p95")
    print()
    print("| threads | runtime | request | " + " | ".join(STAGES) + " |")
    print("|---:|---|---|" + "---:|" * len(STAGES))
    net_rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for rt in args.runtimes:
            inp = Inpainter.default(
                threads=threads, runtime=rt if rt in ("onnx", "compile") else "torch",
                precision="bf16" if rt == "bf16" else "fp32",
            )
            models = Models(inpainter=inp, inpainter_error=None, stereo=SgbmConfig(),
                            stereo_error=None, geometry="off")
            for _ in range(args.warmup):
                inp(classes, mask)
            net = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                inp(classes, mask)
                net.append((time.perf_counter() - t) * 1e3)
            net_rows.append((threads, rt, statistics.median(net), _pct(net, 95)))
            for name, job in jobs.items():
                for _ in range(args.warmup):
                    _one(job, models, DEFAULT_GRID)
                runs = [_one(job, models, DEFAULT_GRID) for _ in range(args.repeats)]
                cells = []
                for st in STAGES:
                    xs = [r[st] for r in runs if st in r]
                    cells.append(f"{_pct(xs, 50):.1f} / {_pct(xs, 95):.1f}" if xs else "-")
                print(f"| {threads} | {rt} | {name} | " + " | ".join(cells) + " |", flush=True)
    print()
    print("Inpainter call alone (256 x 256 map, pooling + network + fusion + calibration):")
    print()
    print("| threads | runtime | p50 ms | p95 ms |")
    print("|---:|---|---:|---:|")
    for threads, rt, p50, p95 in net_rows:
        print(f"| {threads} | {rt} | {p50:.1f} | {p95:.1f} |")


if __name__ == "__main__":
    main()
