"""Load test of the service's replicas: throughput and latency of 1, 2, ... replicas behind
nginx, under the README's three request kinds (bench/locustfile.py).

For each replica count R: starts R ``imagine serve`` processes on free loopback ports
(bench/_serve.py), each sized to ``--workers`` plan workers at 1 torch thread, puts nginx in
front of them with docker/nginx.conf itself (its ``server imagine:8000 ...`` line replaced by
one line per replica, its listen port by a free one; nginx >= 1.22, e.g. Debian's
``apt-get install nginx-light``), posts one request of each kind per replica as a warm-up,
then runs locust headless with a fixed number of closed-loop users for a fixed time. R = 1
goes through the same nginx, so every row pays the same balancer hop. ``--lb client`` drops
nginx and lets the users take the replicas in turn instead (no balancer process at all).

Prints one table: per replica count and request kind the requests answered, errors (any
status but 200), throughput, p50 / p95 latency (client side, exact); per replica count the
CPU the replicas used (their ``process_cpu_seconds_total``, in cores) and the 1-minute load
average at the end of the run.

    pip install -e ".[load]"
    .venv/bin/python bench/load.py [--replicas 1 2] [--users 4] [--duration 60] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench._requests import KINDS, REQUESTS  # noqa: E402
from bench._serve import free_port, running_service, wait_ready  # noqa: E402

NGINX_CONF = ROOT / "docker" / "nginx.conf"
LOCUSTFILE = ROOT / "bench" / "locustfile.py"
UPSTREAM_LINE = "server imagine:8000 resolve max_fails=0;"


@dataclass(frozen=True)
class Row:
    """One replica count's result for one request kind (or ``all``)."""

    replicas: int
    kind: str
    requests: int
    errors: int
    rps: float
    p50_ms: float
    p95_ms: float


def nginx_config(snippet: str, ports: list[int], listen: int, prefix: Path) -> str:
    """docker/nginx.conf (``snippet``) aimed at local replicas on ``ports``, listening on
    ``listen``, wrapped in a main config whose pid, logs and temp files live under ``prefix``."""
    if UPSTREAM_LINE not in snippet or "listen 8000;" not in snippet:
        raise ValueError(f"{NGINX_CONF.name}: no '{UPSTREAM_LINE}' or 'listen 8000;' to replace")
    servers = " ".join(f"server 127.0.0.1:{p} max_fails=0;" for p in ports)
    conf = snippet.replace(UPSTREAM_LINE, servers).replace(
        "listen 8000;", f"listen 127.0.0.1:{listen};"
    )
    temps = "\n".join(
        f"  {t}_temp_path {prefix}/{t};"
        for t in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    (prefix / "imagine.conf").write_text(conf)
    user = "user root;\n" if os.geteuid() == 0 else ""  # workers read the temp files too
    return (
        f"{user}worker_processes 1;\npid {prefix}/nginx.pid;\nerror_log stderr warn;\n"
        f"daemon off;\nevents {{ worker_connections 512; }}\n"
        f"http {{\n  access_log off;\n{temps}\n  include {prefix}/imagine.conf;\n}}\n"
    )


@contextmanager
def running_nginx(ports: list[int]) -> Iterator[str]:
    """nginx with docker/nginx.conf in front of the replicas on ``ports`` -> its base URL."""
    binary = shutil.which("nginx") or next(
        (p for p in ("/usr/sbin/nginx", "/usr/local/sbin/nginx") if Path(p).exists()), None
    )
    if binary is None:
        raise SystemExit("nginx not found: apt-get install nginx-light, or run with --lb client")
    with tempfile.TemporaryDirectory(prefix="imagine-lb-") as tmp:
        prefix = Path(tmp)
        listen = free_port()
        main = prefix / "nginx.conf"
        main.write_text(nginx_config(NGINX_CONF.read_text(), ports, listen, prefix))
        proc = subprocess.Popen([binary, "-p", str(prefix), "-c", str(main), "-e", "stderr"])
        url = f"http://127.0.0.1:{listen}"
        try:
            wait_ready(url, proc, 20.0, "nginx did not start (see its errors above)")
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def cpu_seconds(url: str) -> float:
    """The replica's ``process_cpu_seconds_total`` (its /metrics)."""
    text = httpx.get(url + "/metrics", timeout=5).text
    m = re.search(r"(?m)^process_cpu_seconds_total\s+(\S+)", text)
    if m is None:
        raise SystemExit(f"{url}/metrics has no process_cpu_seconds_total")
    return float(m.group(1))


def warm_up(urls: list[str], target: str) -> None:
    """One request of each kind per replica, through ``target``, each checked to be a 200."""
    with httpx.Client(base_url=target, timeout=60) as http:
        for _ in urls:
            for kind, (body, ctype) in REQUESTS.items():
                r = http.post("/plan", content=body, headers={"Content-Type": ctype})
                if r.status_code != 200:
                    raise SystemExit(f"warm-up {kind}: {r.status_code} {r.text[:300]}")


def run_locust(host: str | None, hosts: list[str], users: int, duration_s: int, out: Path) -> None:
    env = {**os.environ, "IMAGINE_LOAD_OUT": str(out), "IMAGINE_LOAD_HOSTS": ",".join(hosts)}
    cmd = [
        sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless",
        "-u", str(users), "-r", str(users), "-t", f"{duration_s}s", "--stop-timeout", "30",
        "--only-summary", "--loglevel", "WARNING", "--exit-code-on-error", "0",
        "--host", host or hosts[0],
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise SystemExit(f"locust failed ({done.returncode}):\n{done.stderr[-3000:]}")


def rows(replicas: int, records: list[tuple[str, float, bool]], duration_s: int) -> list[Row]:
    """Per kind and for all kinds together: the answered requests, errors, req/s (answered
    requests / duration) and exact p50 / p95 of the answered requests' latency."""
    out = []
    for kind in (*KINDS, "all"):
        sel = [(ms, ok) for name, ms, ok in records if kind in ("all", name)]
        ok_ms = np.array([ms for ms, ok in sel if ok], dtype=float)
        p50, p95 = np.percentile(ok_ms, [50, 95]) if ok_ms.size else (float("nan"),) * 2
        out.append(
            Row(replicas, kind, int(ok_ms.size), sum(not ok for _, ok in sel),
                ok_ms.size / duration_s, float(p50), float(p95))
        )  # fmt: skip
    return out


def run_config(args: argparse.Namespace, replicas: int) -> tuple[list[Row], float, float]:
    """-> the rows, the replicas' CPU use (cores) and the 1-minute load average at the end."""
    serve = ["--workers", str(args.workers), "--torch-threads", "1", "--queue", str(args.queue),
             "--no-access-log", "--log-level", "warning"]  # fmt: skip
    with ExitStack() as stack:
        urls = [stack.enter_context(running_service(serve)) for _ in range(replicas)]
        ports = [int(u.rsplit(":", 1)[1]) for u in urls]
        target = stack.enter_context(running_nginx(ports)) if args.lb == "nginx" else None
        warm_up(urls, target or urls[0])
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "records.json"
            cpu0, t0 = sum(cpu_seconds(u) for u in urls), time.monotonic()
            run_locust(target, [] if target else urls, args.users, args.duration, out)
            cpu1, t1 = sum(cpu_seconds(u) for u in urls), time.monotonic()
            records = [tuple(r) for r in json.loads(out.read_text())]
    return rows(replicas, records, args.duration), (cpu1 - cpu0) / (t1 - t0), os.getloadavg()[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--replicas", type=int, nargs="+", default=[1, 2], help="replica counts to run")
    p.add_argument("--users", type=int, default=4, help="closed-loop locust users (fixed)")
    p.add_argument("--duration", type=int, default=60, help="seconds of load per replica count")
    p.add_argument("--workers", type=int, default=1, help="plan workers per replica")
    p.add_argument("--queue", type=int, default=4, help="queue per replica")
    p.add_argument("--lb", choices=("nginx", "client"), default="nginx",
                   help="nginx with docker/nginx.conf, or users spread over the replicas")  # fmt: skip
    args = p.parse_args()
    if min(args.replicas) < 1 or args.users < 1 or args.duration < 1:
        raise SystemExit("--replicas, --users and --duration must be >= 1")

    results = []
    for n in args.replicas:
        print(
            f"{n} replica(s): starting, then {args.duration} s of load ...",
            file=sys.stderr,
            flush=True,
        )
        results.append((n, *run_config(args, n)))

    print(f"\nPOST /plan, {args.users} closed-loop users, {args.duration} s per row, "
          f"{args.workers} worker(s) per replica, balancer: {args.lb}, {os.cpu_count()} CPUs\n")  # fmt: skip
    print("| replicas | kind | requests | errors | req/s | p50 ms | p95 ms |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for _, table, _, _ in results:
        for r in table:
            print(f"| {r.replicas} | {r.kind} | {r.requests} | {r.errors} | {r.rps:.2f} | "
                  f"{r.p50_ms:.0f} | {r.p95_ms:.0f} |")  # fmt: skip
    print(
        "\n| replicas | all req/s | speed-up | replica CPU (cores) | req/s per core | load avg (1 min) |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    base = results[0][1][-1].rps
    for n, table, cores, load in results:
        total = table[-1].rps
        print(
            f"| {n} | {total:.2f} | {total / base:.2f} | {cores:.2f} | {total / cores:.2f} | {load:.2f} |"
        )


if __name__ == "__main__":
    main()
