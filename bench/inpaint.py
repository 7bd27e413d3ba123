"""Inpainting inference speed and memory on this machine.

For each network configuration and grid size: the median time of one forward pass of the
network alone (batch 1, ``torch.inference_mode``) and of the full ``Inpainter`` call on a
0.2 m map of twice the size (pooling to the working grid, the network, upsampling back), and
the peak resident memory added by running it (``ru_maxrss`` after minus before, measured in a
fresh process per row so rows do not share a peak). Random weights unless ``--weights``.

    .venv/bin/python bench/inpaint.py --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONFIGS = {  # name: (InpaintConfig fields, channels_last, precision)
    "base32": ({}, False, "fp32"),
    "base32-cl": ({}, True, "fp32"),
    "base32-cl-bf16": ({}, True, "bf16"),
    "w24-r16-cl": ({"width": 24, "refine_width": 16}, True, "fp32"),
    "w16-cl": ({"width": 16}, True, "fp32"),
}


def _one(config: str, size: int, threads: int, repeats: int, weights: str | None) -> dict:
    import numpy as np
    import torch

    from perception.inpainting.config import InpaintConfig
    from perception.inpainting.infer import Inpainter
    from perception.inpainting.model import InpaintNet

    torch.set_num_threads(threads)
    opts, channels_last, precision = CONFIGS[config]
    if weights:
        inp = Inpainter.load(weights, precision=precision)
        if not channels_last:
            inp.model = inp.model.to(memory_format=torch.contiguous_format)
    else:
        torch.manual_seed(0)
        cfg = InpaintConfig(**opts)
        inp = Inpainter(
            InpaintNet(cfg), cfg, {"pool_factor": 2}, precision=precision,
            channels_last=channels_last,
        )
    net = inp.model
    rng = np.random.default_rng(0)
    classes = rng.integers(1, 20, (size, size)).astype(np.uint8)
    unknown = rng.random((size, size)) < 0.7
    classes[unknown] = 0
    mask = unknown & (rng.random((size, size)) < 0.8)
    c = torch.from_numpy(classes.astype(np.int64))[None]
    m = torch.from_numpy(mask)[None]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    with torch.inference_mode(), torch.autocast(
        "cpu", dtype=torch.bfloat16, enabled=precision == "bf16"
    ):
        net(c, m)
        for _ in range(repeats):
            t0 = time.perf_counter()
            net(c, m)
            times.append(time.perf_counter() - t0)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fine_c = np.repeat(np.repeat(classes, 2, 0), 2, 1)
    fine_m = np.repeat(np.repeat(mask, 2, 0), 2, 1)
    inp(fine_c, fine_m)
    e2e = []
    for _ in range(max(3, repeats // 2)):
        t0 = time.perf_counter()
        inp(fine_c, fine_m)
        e2e.append(time.perf_counter() - t0)
    return {
        "config": config,
        "size": size,
        "params": sum(p.numel() for p in net.parameters()),
        "net_ms": 1000 * statistics.median(times),
        "net_min_ms": 1000 * min(times),
        "e2e_ms": 1000 * statistics.median(e2e),
        "peak_mb": (rss1 - rss0) / 1024,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per row (default 10)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="working grid sizes")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--weights", default=None, help="time these weights instead of random ones")
    ap.add_argument("--one", nargs=2, metavar=("CONFIG", "SIZE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(_one(args.one[0], int(args.one[1]), args.threads, args.repeats,
                              args.weights)))  # fmt: skip
        return 0
    print(f"threads {args.threads}, cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    print("| config | params | grid | net median ms | net min ms | Inpainter (2x grid) ms | "
          "peak RSS +MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for config in args.configs:
        for size in args.sizes:
            cmd = [sys.executable, __file__, "--one", config, str(size), "--threads",
                   str(args.threads), "--repeats", str(args.repeats)]  # fmt: skip
            if args.weights:
                cmd += ["--weights", args.weights]
            r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            print(f"| {r['config']} | {r['params']:,} | {r['size']}x{r['size']} | "
                  f"{r['net_ms']:.1f} | {r['net_min_ms']:.1f} | {r['e2e_ms']:.1f} | "
                  f"{r['peak_mb']:.0f} |", flush=True)  # fmt: skip
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
