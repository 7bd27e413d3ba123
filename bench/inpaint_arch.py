"""Inpainting architectures side by side: size, cost and CPU latency of each network.

For each configuration (``--configs``, names in ``CONFIGS``; random weights, speed does not
depend on them): parameters, the export's file size (``save_export``), GFLOP of one forward
pass at the working grid (``torch.utils.flop_counter``: convolutions and matrix products; the
FFTs of ``lama`` are not counted), and the forward pass of the network alone at the working
grid (batch 1, ``torch.inference_mode``, channels_last as in ``Inpainter``) with 1 and 2 torch
threads, p50 / p95 ms. The runs are interleaved: every round times each (configuration,
threads) once in turn, so a change of the machine's load hits all rows alike. Also the whole
``Inpainter`` call on a map of ``--map`` cells (pooled by ``--map / --grid`` to the working grid)
at 2 threads, and ONNX Runtime (``runtime.export_onnx``, CPU provider) at 1 and 2 intra-op
threads where the architecture exports, and with ``--compile`` ``torch.compile`` (inductor,
default mode; the compile time and the largest difference from eager are printed). The load
average before and after is printed: on a shared machine read the rows against each other.

    .venv/bin/python bench/inpaint_arch.py --repeats 20
    .venv/bin/python bench/inpaint_arch.py --configs lama unet --grid 256 --map 256
    .venv/bin/python bench/inpaint_arch.py --configs unet-w24-l5 lama-w24-b6 --compile
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONFIGS: dict[str, dict[str, Any]] = {  # name: InpaintConfig fields (all read the prior)
    "deepfill-w32": {"arch": "deepfill", "width": 32},
    "deepfill-w16": {"arch": "deepfill", "width": 16},
    "lama-w32-b6": {"arch": "lama", "width": 32, "blocks": 6},
    "lama-w24-b6": {"arch": "lama", "width": 24, "blocks": 6},
    "lama-w32-b9": {"arch": "lama", "width": 32, "blocks": 9},
    "unet-w32-l5": {"arch": "unet", "width": 32, "levels": 5},
    "unet-w24-l5": {"arch": "unet", "width": 24, "levels": 5},
    "unet-w16-l5": {"arch": "unet", "width": 16, "levels": 5},
}
DEFAULT = ["deepfill-w32", "lama-w32-b6", "lama-w24-b6", "unet-w32-l5", "unet-w24-l5"]


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def _map(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A map of ``size`` cells with 80 % of its cells unknown, most of them in the mask."""
    rng = np.random.default_rng(seed)
    classes = rng.integers(1, 20, (size, size)).astype(np.uint8)
    unknown = rng.random((size, size)) < 0.8
    classes[unknown] = 0
    return classes, unknown & (rng.random((size, size)) < 0.9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=DEFAULT, choices=sorted(CONFIGS))
    ap.add_argument("--grid", type=int, default=128, help="working grid side (default 128)")
    ap.add_argument(
        "--map", type=int, default=256, help="map side for the Inpainter call (default 256)"
    )
    ap.add_argument("--repeats", type=int, default=20, help="timed rounds (default 20)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed rounds first (default 2)")
    ap.add_argument("--no-onnx", action="store_true", help="skip ONNX Runtime")
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile (inductor; needs a C++ compiler)")
    args = ap.parse_args()
    if args.map % args.grid:
        raise SystemExit(f"--map {args.map} must be a multiple of --grid {args.grid}")

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from perception.inpainting.checkpoint import save_export
    from perception.inpainting.config import InpaintConfig
    from perception.inpainting.infer import Inpainter
    from perception.inpainting.model import InpaintNet, encode_input

    load0 = os.getloadavg()
    factor = args.map // args.grid
    rows: dict[str, dict[str, Any]] = {}
    runners: list[tuple[str, str, Any]] = []  # (config, column, zero-argument callable)
    classes, mask = _map(args.grid)
    fine_c, fine_m = _map(args.map, 1)
    ort: Any = None
    if not args.no_onnx:
        try:
            import onnxruntime

            ort = onnxruntime
        except ImportError:
            print("onnxruntime not installed: no ONNX columns")
    for name in args.configs:
        torch.manual_seed(0)
        cfg = InpaintConfig(prior=True, **CONFIGS[name])
        net = InpaintNet(cfg).eval()
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "w.pt"
            save_export(path, net, cfg, {"pool_factor": factor})
            mb = path.stat().st_size / 1e6
        c = torch.from_numpy(classes.astype(np.int64))[None]
        m = torch.from_numpy(mask)[None]
        x = encode_input(c, m, cfg.prior)
        with torch.inference_mode():
            counter = FlopCounterMode(display=False)
            with counter:
                net.forward_encoded(x)
        row: dict[str, Any] = {
            "params": sum(p.numel() for p in net.parameters()),
            "mb": mb,
            "gflop": counter.get_total_flops() / 1e9,
            "times": {},
        }
        rows[name] = row
        inp = Inpainter(net, cfg, {"pool_factor": factor})  # channels_last, like Inpainter.load
        model = inp.model

        def forward(model: Any = model, x: Any = x) -> None:
            with torch.inference_mode():
                model.forward_encoded(x.contiguous(memory_format=torch.channels_last))

        def call(inp: Any = inp) -> None:
            inp(fine_c, fine_m)

        for threads in (1, 2):
            runners.append((name, f"torch{threads}", (threads, forward)))
        if args.compile:
            try:
                t0 = time.perf_counter()
                compiled: Any = torch.compile(model.forward_encoded)
                xc = x.contiguous(memory_format=torch.channels_last)
                with torch.inference_mode():
                    got = compiled(xc).refined
                    want = model.forward_encoded(xc).refined
                row["compile_s"] = time.perf_counter() - t0
                row["compile_diff"] = float((got - want).abs().max())

                def run_compiled(fn: Any = compiled, xc: Any = xc) -> None:
                    with torch.inference_mode():
                        fn(xc)

                for threads in (1, 2):
                    runners.append((name, f"compile{threads}", (threads, run_compiled)))
            except Exception as exc:  # no compiler, unsupported op: the table says why
                row["compile_error"] = f"{type(exc).__name__}: {exc}"
        runners.append((name, "inpainter2", (2, call)))
        if ort is not None:
            from perception.inpainting.runtime import export_onnx

            try:
                data = export_onnx(InpaintNet(cfg).eval(), (args.grid, args.grid))
            except Exception as exc:  # report and go on: the table says why
                row["onnx_error"] = f"{type(exc).__name__}: {exc}"
                data = None
            if data is not None:
                xn = x.numpy()
                for threads in (1, 2):
                    so = ort.SessionOptions()
                    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                    so.intra_op_num_threads = threads
                    so.inter_op_num_threads = 1
                    sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])

                    def run_onnx(sess: Any = sess, xn: Any = xn) -> None:
                        sess.run(None, {"x": xn})

                    runners.append((name, f"onnx{threads}", (0, run_onnx)))
    for rnd in range(args.warmup + args.repeats):
        for name, col, (threads, fn) in runners:
            if threads:
                torch.set_num_threads(threads)
            t0 = time.perf_counter()
            fn()
            dt = time.perf_counter() - t0
            if rnd >= args.warmup:
                rows[name]["times"].setdefault(col, []).append(dt)
    load1 = os.getloadavg()

    print(
        f"working grid {args.grid}x{args.grid}, Inpainter on {args.map}x{args.map} maps "
        f"(pool {factor}), {args.repeats} interleaved rounds; load average before "
        f"{load0[0]:.1f}, after {load1[0]:.1f}; torch {torch.__version__}"
    )
    print(
        "| config | params | weights MB | GFLOP | torch 1t p50 / p95 ms | torch 2t p50 / p95 ms "
        "| Inpainter 2t p50 ms | ONNX 1t p50 ms | ONNX 2t p50 ms |"
        + (" compile 1t p50 ms | compile 2t p50 ms |" if args.compile else "")
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if args.compile else ""))
    for name, row in rows.items():
        t = row["times"]

        def cell(col: str, p95: bool = True, t: dict = t) -> str:
            if col not in t:
                return "n/a"
            return f"{_pct(t[col], 50):.1f}" + (f" / {_pct(t[col], 95):.1f}" if p95 else "")

        print(
            f"| {name} | {row['params']:,} | {row['mb']:.1f} | {row['gflop']:.2f} | "
            f"{cell('torch1')} | {cell('torch2')} | {cell('inpainter2', False)} | "
            f"{cell('onnx1', False)} | {cell('onnx2', False)} |"
            + (f" {cell('compile1', False)} | {cell('compile2', False)} |" if args.compile else "")
        )
    for name, row in rows.items():
        if "compile_s" in row:
            print(f"{name}: torch.compile took {row['compile_s']:.1f} s (first call); largest "
                  f"logit difference from eager {row['compile_diff']:.2e}")
        if "compile_error" in row:
            print(f"{name}: torch.compile failed ({row['compile_error'][:200]})")
        if "onnx_error" in row:
            print(f"{name}: no ONNX export ({row['onnx_error'][:200]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
