"""The service under attack: README lidar requests while another client sends maximum-size
stereo requests, with the server's memory sampled throughout.

Starts ``imagine serve`` (one worker, default limits and deadline, the shipped weights) on a
free loopback port, then:

1. baseline: ``--n`` README lidar requests (service/samples/scan.bin + .label, goal 30,0)
   one after another -> p50 / p95;
2. attack: ``--attackers`` threads post the largest stereo request the limits allow (two
   single-colour images of ``--attack-mpx`` megapixels, PNG, with a labels image: small files,
   the most work per byte) back to back for ``--seconds``, while the main thread repeats the
   lidar request -> its p50 / p95 / max, and the attackers' status codes;
3. after: ``/readyz`` and one more lidar request, whose JSON (timings removed) must equal the
   baseline's byte for byte.

The server's resident memory (VmRSS from /proc) is sampled every 50 ms. Every loop is bounded
in count and time and the server is stopped at the end; only 127.0.0.1 is contacted.

    .venv/bin/python bench/hardening.py [--seconds 30] [--attackers 2]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "service" / "samples"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _png(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return buf.tobytes()


def _lidar(client: httpx.Client, url: str) -> tuple[float, int, dict | None]:
    files = {"scan": ("scan.bin", (SAMPLES / "scan.bin").read_bytes()),
             "labels": ("scan.label", (SAMPLES / "scan.label").read_bytes())}
    t0 = time.perf_counter()
    r = client.post(f"{url}/plan", files=files, data={"goal": "30,0"})
    dt = time.perf_counter() - t0
    body = r.json() if r.status_code == 200 else None
    if body is not None:
        body.pop("timings_ms", None)
    return dt, r.status_code, body


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--attackers", type=int, default=2)
    ap.add_argument("--attack-mpx", type=float, default=3.9)
    ap.add_argument("--n", type=int, default=10)
    args = ap.parse_args()
    port = _port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--log-level",
         "warning"], cwd=ROOT)
    samples: list[float] = []
    stop = threading.Event()
    try:
        with httpx.Client(timeout=60) as c:
            for _ in range(600):
                try:
                    if c.get(f"{url}/readyz").status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(0.1)

            def sample() -> None:
                while not stop.is_set():
                    samples.append(_rss_mb(server.pid))
                    time.sleep(0.05)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            rss_idle = _rss_mb(server.pid)
            base = [_lidar(c, url) for _ in range(args.n)]
            ref = base[-1][2]
            t_base = sorted(b[0] for b in base)

            side = int((args.attack_mpx * 1e6) ** 0.5)
            img = _png(np.full((side, side, 3), 120, np.uint8))
            lab = _png(np.full((side, side), 40, np.uint8))
            codes: list[int] = []
            attack_end = time.monotonic() + args.seconds

            def attack() -> None:
                with httpx.Client(timeout=120) as a:
                    while time.monotonic() < attack_end:
                        r = a.post(f"{url}/plan", files={"left": ("l.png", img, "image/png"),
                                                         "right": ("r.png", img, "image/png"),
                                                         "labels": ("x.png", lab, "image/png")},
                                   data={"goal": "10,0"})
                        codes.append(r.status_code)

            threads = [threading.Thread(target=attack) for _ in range(args.attackers)]
            for t in threads:
                t.start()
            time.sleep(1.0)
            under: list[tuple[float, int, dict | None]] = []
            while time.monotonic() < attack_end:
                under.append(_lidar(c, url))
            for t in threads:
                t.join()
            ready = c.get(f"{url}/readyz").status_code
            after = _lidar(c, url)
            stop.set()
            sampler.join()
    finally:
        server.terminate()
        server.wait(timeout=30)

    def stats(ts: list[float]) -> str:
        ts = sorted(ts)
        return (f"{1e3 * ts[len(ts) // 2]:.0f} / {1e3 * ts[int(0.95 * (len(ts) - 1))]:.0f} / "
                f"{1e3 * ts[-1]:.0f}")

    ok_under = [u for u in under if u[1] == 200]
    print(f"{args.attackers} attackers x {side}x{side} px stereo + labels for {args.seconds:g} s, "
          "1 worker, default deadline")
    print("| measure | value |")
    print("|---|---|")
    print(f"| lidar alone, p50 / p95 / max ms ({len(base)}) | {stats(t_base)} |")
    print(f"| lidar under attack, p50 / p95 / max ms ({len(under)}) | "
          f"{stats([u[0] for u in under])} |")
    print(f"| lidar under attack, status codes | "
          f"{json.dumps({str(k): [u[1] for u in under].count(k) for k in sorted({u[1] for u in under})})} |")
    print(f"| attacker status codes | "
          f"{json.dumps({str(k): codes.count(k) for k in sorted(set(codes))})} |")
    print(f"| server RSS idle / peak MB | {rss_idle:.0f} / {max(samples):.0f} |")
    print(f"| /readyz after | {ready} |")
    print(f"| lidar result after == before (JSON, timings removed) | {after[2] == ref} |")
    return 0 if ready == 200 and after[2] == ref and len(ok_under) == len(under) else 1


if __name__ == "__main__":
    sys.exit(main())
