"""The inpainting network on each runtime: torch eager fp32, ONNX Runtime fp32, ONNX Runtime
int8 (static QDQ quantisation, per-channel weights, calibrated on validation inputs).

Inputs: encoded working-resolution maps (1, C, 128, 128) of BEV pairs from a pair directory
(``imagine dataset`` output, ``--pairs DIR``: validation sequence 13 calibrates, 14 is compared), the
shipped weights. Prints p50 / p95 ms per forward pass (network only: no pooling, fusion or
calibration) and, for each runtime, the share of hole cells (the cells the network fills)
whose argmax class equals torch fp32's, and the mean |obstacle probability| difference there.
Runs are interleaved, so load from other processes hits every runtime alike.

    .venv/bin/python bench/inpaint_runtimes.py --pairs DIR [--calib 16] [--eval 32]
        [--repeats 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def _encoded(files: list[Path], inp) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x (1, C, h, w) float32, hole (h, w) bool) per pair at the working resolution."""
    import torch

    from perception.inpainting.model import encode_input
    from perception.inpainting.resample import pad_to_multiple, pool_map

    out = []
    k = inp.pool_factor
    for f in files:
        d = np.load(f)
        pc, pm = pad_to_multiple(d["input"], d["mask"], k * inp.config.multiple)
        cc, cm = pool_map(pc, pm, k, class_rule=inp.config.pool)
        c = torch.from_numpy(cc.astype(np.int64))[None]
        x = encode_input(c, torch.from_numpy(cm)[None], inp.config.prior)
        out.append((x.numpy(), cm & (cc == 0)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=Path, required=True, help="pair folder DIR/XX/*.npz")
    ap.add_argument("--calib-seq", default="13", help="sequence whose pairs calibrate int8")
    ap.add_argument("--eval-seq", default="14", help="sequence whose pairs are compared")
    ap.add_argument("--calib", type=int, default=16, help="calibration pairs")
    ap.add_argument("--eval", type=int, default=32, help="compared pairs")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import onnxruntime as ort
    import torch
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    from perception.inpainting.infer import Inpainter
    from perception.inpainting.model import OBSTACLE_CHANNELS
    from perception.inpainting.runtime import export_onnx

    torch.set_num_threads(args.threads)
    inp = Inpainter.default(threads=args.threads)
    net = inp.model.to(memory_format=torch.contiguous_format)

    def pairs(seq: str, n: int) -> list[Path]:
        files = sorted((args.pairs / seq).glob("*.npz"))
        if not files:
            raise SystemExit(f"{args.pairs / seq}: no pairs (make them with imagine dataset)")
        step = max(1, len(files) // n)
        return files[::step][:n]

    calib = _encoded(pairs(args.calib_seq, args.calib), inp)
    evals = _encoded(pairs(args.eval_seq, args.eval), inp)
    shape = calib[0][0].shape[-2:]
    tmp = Path(tempfile.mkdtemp(prefix="inpaint-runtimes-"))
    fp32_path, int8_path = tmp / "inpaint.onnx", tmp / "inpaint.int8.onnx"
    fp32_path.write_bytes(export_onnx(net, (int(shape[0]), int(shape[1])), inp.meta, inp.version))

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(calib)

        def get_next(self) -> dict[str, np.ndarray] | None:
            item = next(self.it, None)
            return None if item is None else {"x": item[0]}

    quantize_static(str(fp32_path), str(int8_path), Reader(), quant_format=QuantFormat.QDQ,
                    per_channel=True, weight_type=QuantType.QInt8,
                    activation_type=QuantType.QUInt8)

    def session(path: Path):
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return lambda x: s.run(None, {"x": x})[0][0]

    # Torch as the Inpainter runs it: channels-last (oneDNN's preferred layout on CPU).
    import copy

    net_cl = copy.deepcopy(net).to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def torch_run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            t = torch.from_numpy(x).contiguous(memory_format=torch.channels_last)
            logits = net_cl.forward_encoded(t).refined
            return torch.softmax(logits.float(), dim=1)[0].numpy()

    runs = {"torch fp32": torch_run, "onnx fp32": session(fp32_path),
            "onnx int8": session(int8_path)}
    obst = OBSTACLE_CHANNELS.numpy()
    ref = [torch_run(x) for x, _ in evals]
    quality = {}
    for name, fn in runs.items():
        same, diff, n = 0, 0.0, 0
        for (x, hole), want in zip(evals, ref, strict=True):
            got = fn(x)
            same += int((got.argmax(0) == want.argmax(0))[hole].sum())
            diff += float(np.abs(got[obst].sum(0) - want[obst].sum(0))[hole].sum())
            n += int(hole.sum())
        quality[name] = (same / max(n, 1), diff / max(n, 1))
    times: dict[str, list[float]] = {k: [] for k in runs}
    for i in range(args.repeats + 2):
        x = evals[i % len(evals)][0]
        for name, fn in runs.items():
            t = time.perf_counter()
            fn(x)
            if i >= 2:
                times[name].append((time.perf_counter() - t) * 1e3)
    print(f"network forward at {shape[0]}x{shape[1]} (working grid), {args.threads} threads, "
          f"{args.repeats} interleaved runs; agreement over the hole cells of {len(evals)} "
          f"pairs of sequence {args.eval_seq}; load average {os.getloadavg()[0]:.2f}\n")
    print("| runtime | p50 ms | p95 ms | argmax = torch fp32 | mean abs obstacle-p diff |")
    print("|---|---:|---:|---:|---:|")
    for name, ts in times.items():
        agree, dp = quality[name]
        print(f"| {name} | {np.percentile(ts, 50):.1f} | {np.percentile(ts, 95):.1f} | "
              f"{100 * agree:.2f} % | {dp:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
