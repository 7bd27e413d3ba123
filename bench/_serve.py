"""``imagine serve`` in a subprocess for the benches: start on a free loopback port, wait for
``/readyz``, stop the whole process group afterwards (SIGINT, then SIGKILL)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, proc: subprocess.Popen, timeout_s: float, error: str) -> None:
    """Poll ``url``/readyz until it answers 200; SystemExit(``error``) if ``proc`` ends or
    ``timeout_s`` passes first."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(error)
        time.sleep(0.2)


@contextmanager
def running_service(args: list[str], ready_timeout_s: float = 120.0) -> Iterator[str]:
    """``imagine serve --port PORT *args`` -> its base URL once ready; stopped on exit."""

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), *args]
    server = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
    try:
        wait_ready(url, server, ready_timeout_s, "server did not become ready")
        yield url
    finally:
        os.killpg(server.pid, signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
