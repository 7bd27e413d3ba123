"""Latency and throughput of ``POST /plan`` over loopback HTTP.

Starts ``imagine serve`` on 127.0.0.1 (a free port) in a subprocess, waits for /readyz, then
for each input posts a bounded number of requests: sequentially (one client), and from
``--clients`` concurrent clients (threads with one httpx connection each). Prints p50/p95
latency (client-side wall time per request) and throughput, and stops the server.

Inputs: the shipped samples (``service/samples``: lidar wedge scan + labels, BEV PNG, stereo
pair 1242 x 375 + labels image) and a full 360-degree HDL-64E-like scan of the same street
generated in memory (the size a real KITTI scan has). Without ``--weights`` and without a
shipped ``weights/inpaint.pt``, a random-weight checkpoint of the default ``InpaintConfig`` is
written to a temp file: the compute is the same as for trained weights of that architecture.

    .venv/bin/python bench/service.py [--requests 40] [--clients 4] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench._serve import running_service  # noqa: E402


def _random_weights(path: Path) -> None:
    import torch

    from perception.inpainting.checkpoint import save_export
    from perception.inpainting.config import InpaintConfig
    from perception.inpainting.model import InpaintNet

    torch.manual_seed(0)
    cfg = InpaintConfig()
    save_export(path, InpaintNet(cfg), cfg, {"pool_factor": 2, "name": "random-default-config"})


def _inputs(samples: Path) -> dict[str, dict]:
    from perception.synth.lidar import MeshScene
    from service.samples.make_samples import build_scene, make_scan

    def f(name: str, ctype: str = "application/octet-stream") -> tuple[str, bytes, str]:
        return (name, (samples / name).read_bytes(), ctype)

    full = make_scan(MeshScene(build_scene(0)), 0)
    return {
        f"lidar full scan ({len(full.points)} pts) + labels": {
            "scan": ("full.bin", full.points.tobytes(), "application/octet-stream"),
            "labels": ("full.label", full.labels.tobytes(), "application/octet-stream"),
        },
        "lidar wedge sample + labels": {"scan": f("scan.bin"), "labels": f("scan.label")},
        "bev sample": {"bev": f("bev.png", "image/png")},
        "stereo 1242x375 + labels": {
            "left": f("left.png", "image/png"),
            "right": f("right.png", "image/png"),
            "labels": f("left_labels.png", "image/png"),
            "calib": f("calib.txt", "text/plain"),
        },
    }


def _post(http: httpx.Client, files: dict, data: dict) -> tuple[float, dict]:
    t0 = time.perf_counter()
    r = http.post("/plan", files=files, data=data)
    dt = time.perf_counter() - t0
    if r.status_code != 200:
        raise SystemExit(f"POST /plan failed: {r.status_code} {r.text[:300]}")
    return dt, r.json()["timings_ms"]


def _run(url: str, files: dict, data: dict, n: int, clients: int) -> tuple[list[float], float]:
    """n requests from `clients` threads -> (latencies s, wall s)."""
    lat: list[float] = []
    lock = threading.Lock()
    counter = iter(range(n))

    def worker() -> None:
        with httpx.Client(base_url=url, timeout=120) as http:
            while True:
                with lock:
                    if next(counter, None) is None:
                        return
                dt, _ = _post(http, files, data)
                with lock:
                    lat.append(dt)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return lat, time.perf_counter() - t0


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=40, help="requests per input and mode")
    ap.add_argument("--stereo-requests", type=int, default=12, help="requests for stereo")
    ap.add_argument("--clients", type=int, default=4, help="concurrent clients")
    ap.add_argument("--workers", type=int, default=2, help="server plan workers")
    ap.add_argument("--torch-threads", type=int, default=1, help="server torch threads (1)")
    ap.add_argument("--weights", type=Path, default=None, help="inpainting checkpoint")
    ap.add_argument("--unknown", default="inpaint", choices=("inpaint", "free", "occupied"))
    ap.add_argument("--goal", default="30,0", help="goal 'x,y' metres")
    args = ap.parse_args(argv)
    # A terminated bench still runs its `finally`, which stops the server it started.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    tmp = Path(tempfile.mkdtemp(prefix="bench-service-"))
    weights = args.weights
    shipped = ROOT / "weights" / "inpaint.pt"
    if weights is None and args.unknown == "inpaint":
        if shipped.is_file():
            weights = shipped
        else:
            weights = tmp / "random.pt"
            _random_weights(weights)
    args_ = ["--workers", str(args.workers), "--queue", str(4 * args.clients),
             "--log-level", "warning"]  # fmt: skip
    if weights is not None:
        args_ += ["--weights", str(weights)]
    args_ += ["--torch-threads", str(args.torch_threads)]
    cmd = ["serve", *args_]
    try:
        with running_service(args_) as url:
            model = httpx.get(url + "/version").json()["models"]["inpainter"]
            print(f"server: {' '.join(cmd)}")
            print(f"unknown={args.unknown}; inpainter: {model.get('name')} ({weights}); "
                  f"cpus: {os.cpu_count()}; clients: {args.clients}\n")  # fmt: skip
            data = {"goal": args.goal, "unknown": args.unknown}
            print("| input | mode | requests | p50 ms | p95 ms | req/s | server stages (median ms) |")
            print("|---|---|---:|---:|---:|---:|---|")
            for name, files in _inputs(ROOT / "service" / "samples").items():
                n = args.stereo_requests if name.startswith("stereo") else args.requests
                with httpx.Client(base_url=url, timeout=120) as http:
                    for _ in range(2):  # warm caches and connections
                        _post(http, files, data)
                    stages: dict[str, list[float]] = {}
                    lat = []
                    t0 = time.perf_counter()
                    for _ in range(n):
                        dt, timings = _post(http, files, data)
                        lat.append(dt)
                        for k, v in timings.items():
                            stages.setdefault(k, []).append(v)
                    wall = time.perf_counter() - t0
                st = ", ".join(f"{k} {statistics.median(v):.0f}" for k, v in stages.items())
                print(f"| {name} | sequential | {n} | {_pct(lat, 50):.0f} | {_pct(lat, 95):.0f} "
                      f"| {n / wall:.1f} | {st} |")  # fmt: skip
                lat, wall = _run(url, files, data, n, args.clients)
                print(f"| {name} | {args.clients} clients | {n} | {_pct(lat, 50):.0f} | "
                      f"{_pct(lat, 95):.0f} | {n / wall:.1f} | |")  # fmt: skip
    finally:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
