"""Overhead of the operations middleware (request id, Prometheus metrics, JSON access log).

Three builds of the same app, served in-process by ``TestClient`` (no network, so the
middleware's share is as large as it gets):

* ``bare``: ``service.observability.RequestObserver`` removed from the app (no request ids,
  no metrics, no access log; the in-flight gauge is not updated either);
* ``ids``: the observer with ``metrics=False, access_log=False`` (request ids only);
* ``full``: the default (request ids, metrics, one JSON access line per request written by a
  ``JsonFormatter`` handler to ``os.devnull``, so formatting and writing are counted).

Each round sends ``--per-round`` requests per build, one request per build in turn (shuffled),
for ``--rounds`` rounds; the script prints the median and p90 per request of ``GET /healthz`` and of a small
``POST /plan`` (a 256 x 256 BEV PNG, ``unknown=free``, JSON out), and the median overhead
against ``bare``.

A request through the whole app costs milliseconds and varies by more than the observer adds,
so the script also times the observer alone: ``--direct`` ASGI calls of ``RequestObserver``
around an app that answers at once with a recorded response (the ``/healthz`` body, and the
real JSON plan body, ~0.5 MB, whose ``timings_ms`` the observer reads), against that app
called bare.

    .venv/bin/python bench/ops_overhead.py [--rounds 5] [--per-round 40] [--direct 20000]
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import random
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench/service.py would shadow the service package

from fastapi import FastAPI  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402

from service.app import create_app  # noqa: E402
from service.observability import ACCESS_LOGGER, JsonFormatter, RequestObserver  # noqa: E402
from service.settings import ServiceSettings  # noqa: E402

BUILDS = ("bare", "ids", "full")
Headers = list[tuple[bytes, bytes]]


def build(name: str) -> FastAPI:
    """One of the three builds (see the module docstring)."""
    on = name == "full"
    app = create_app(
        ServiceSettings(segmenter=False, workers=1, queue=8, metrics=on, access_log=on)
    )
    if name == "bare":  # before the middleware stack is built (on the first request)
        app.user_middleware = [m for m in app.user_middleware if m.cls is not RequestObserver]
    return app


def wait_ready(client: TestClient) -> None:
    deadline = time.monotonic() + 120
    while client.get("/readyz").status_code != 200:
        if time.monotonic() > deadline:
            raise SystemExit(f"not ready: {client.get('/readyz').text}")
        time.sleep(0.05)


def bev_png() -> bytes:
    return (ROOT / "service" / "samples" / "bev.png").read_bytes()


def canned_app(headers: Headers, body: bytes):  # noqa: ANN201 - an ASGI callable
    """An ASGI app that answers every request with ``headers`` and ``body`` at once."""

    async def app(scope: dict, receive: object, send) -> None:  # noqa: ANN001
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    return app


def time_direct(metrics: object, canned: dict[str, tuple[str, Headers, bytes]], n: int) -> None:
    """Microseconds per call of the observer alone (see the module docstring)."""

    async def noop_send(message: dict) -> None:
        return None

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def run(app, path: str) -> float:  # noqa: ANN001
        scope = {
            "type": "http", "method": "GET" if path == "/healthz" else "POST", "path": path,
            "headers": [(b"x-request-id", b"bench")], "client": ("127.0.0.1", 1),
        }  # fmt: skip
        t0 = time.perf_counter()
        for _ in range(n):
            await app(dict(scope), receive, noop_send)
        return (time.perf_counter() - t0) / n * 1e6

    print(f"\nThe observer alone, {n} ASGI calls each, us per call (median of 5 runs):\n")
    print("| response | bare app | + ids | + ids, metrics, JSON log | overhead (full) |")
    print("|---|---:|---:|---:|---:|")
    for label, (path, headers, body) in canned.items():
        inner = canned_app(headers, body)
        builds = {
            "bare": inner,
            "ids": RequestObserver(inner, metrics=None, log=False),
            "full": RequestObserver(inner, metrics=metrics, log=True),
        }
        us = {k: statistics.median(asyncio.run(run(a, path)) for _ in range(5))
              for k, a in builds.items()}  # fmt: skip
        print(f"| {label} | {us['bare']:.1f} | {us['ids']:.1f} | {us['full']:.1f} | "
              f"{us['full'] - us['bare']:+.1f} us |")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--per-round", type=int, default=40)
    ap.add_argument("--direct", type=int, default=20000)
    args = ap.parse_args()

    sink = open(os.devnull, "w")  # noqa: SIM115 - lives as long as the run
    handler = logging.StreamHandler(sink)
    handler.setFormatter(JsonFormatter())
    access = logging.getLogger(ACCESS_LOGGER)
    access.addHandler(handler)
    access.setLevel(logging.INFO)
    access.propagate = False

    files = {"bev": ("bev.png", bev_png(), "image/png")}
    data = {"goal": "30,0", "unknown": "free"}
    requests = {
        "GET /healthz": lambda c: c.get("/healthz"),
        "POST /plan (bev)": lambda c: c.post("/plan", files=files, data=data),
    }
    times: dict[tuple[str, str], list[float]] = {(r, b): [] for r in requests for b in BUILDS}
    clients = {}
    for name in BUILDS:
        c = TestClient(build(name))
        c.__enter__()
        wait_ready(c)
        clients[name] = c
    canned: dict[str, tuple[str, Headers, bytes]] = {}
    try:
        for label, call in requests.items():
            r = call(clients["bare"])  # a real response of each kind, for the direct timing
            headers = [(k.encode(), v.encode()) for k, v in r.headers.items()]
            path = "/healthz" if label.startswith("GET") else "/plan"
            canned[f"{label}, {len(r.content) / 1e3:.0f} kB"] = (path, headers, r.content)
        for call in requests.values():  # warm-up: numba, first-request paths
            for c in clients.values():
                for _ in range(5):
                    assert call(c).status_code == 200
        rng = random.Random(0)
        for _ in range(args.rounds):
            for label, call in requests.items():
                for _ in range(args.per_round):
                    # One request per build in turn, in a shuffled order: load from other
                    # processes drifts over seconds and hits the three builds alike.
                    for name in rng.sample(BUILDS, len(BUILDS)):
                        t0 = time.perf_counter()
                        r = call(clients[name])
                        times[label, name].append((time.perf_counter() - t0) * 1e3)
                        assert r.status_code == 200, r.text
                        assert ("x-request-id" in r.headers) == (name != "bare")
    finally:
        for c in clients.values():
            c.__exit__(None, None, None)

    n = args.rounds * args.per_round
    print(f"{n} requests per build and request; ms per request (TestClient, in-process)\n")
    print("| request | build | median ms | p90 ms | median overhead vs bare |")
    print("|---|---|---:|---:|---:|")
    for label in requests:
        base = statistics.median(times[label, "bare"])
        for name in BUILDS:
            xs = sorted(times[label, name])
            med = statistics.median(xs)
            p90 = xs[int(0.9 * (len(xs) - 1))]
            extra = ""
            if name != "bare":
                extra = f"{(med - base) * 1e3:+.0f} us ({(med / base - 1) * 100:+.1f} %)"
            print(f"| {label} | {name} | {med:.2f} | {p90:.2f} | {extra} |")
    if args.direct > 0:
        time_direct(clients["full"].app.state.runtime.metrics, canned, args.direct)


if __name__ == "__main__":
    main()
