"""Locust scenario: the README's three requests against ``POST /plan``, mixed in equal shares.

- ``lidar``: the shipped wedge scan + its labels, goal 30,0 -> JSON plan
- ``bev``: the shipped BEV image, goal 30,0, ``format=png`` -> PNG panel
- ``stereo``: the shipped 1242 x 375 pair + labels image + calibration, goal 25,0 -> JSON plan

Each multipart body is encoded once, at import (bench/_requests.py), so a user costs the load generator little CPU
(the generator shares the machine with the service in bench/load.py). Users are closed-loop:
each sends its next request as soon as the last one is answered, so the offered load is the
user count. Any status but 200 is a failure.

    pip install -e ".[load]"
    locust -f bench/locustfile.py --host http://127.0.0.1:8000 --headless -u 4 -t 60s

Two environment variables serve bench/load.py: ``IMAGINE_LOAD_HOSTS`` (comma-separated base
URLs) spreads the users over several replicas in turn with no balancer in between, and
``IMAGINE_LOAD_OUT`` names a JSON file that receives every request's kind, latency (ms) and
outcome when the run ends (exact percentiles; locust's own are rounded to 2 digits).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
from pathlib import Path
from typing import Any

from locust import FastHttpUser, constant, events, task

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._requests import REQUESTS  # noqa: E402

HOSTS = [h for h in os.environ.get("IMAGINE_LOAD_HOSTS", "").split(",") if h]
_next_host = itertools.cycle(HOSTS) if HOSTS else None
_records: list[tuple[str, float, bool]] = []


class PlanUser(FastHttpUser):
    """One closed-loop client posting the three request kinds in random order."""

    wait_time = constant(0)
    # A plan may queue behind others; the service's own deadline is 10 s.
    network_timeout = 30.0
    connection_timeout = 5.0

    def __init__(self, environment: Any) -> None:
        if _next_host is not None:
            self.host = next(_next_host)
        super().__init__(environment)

    def _plan(self, kind: str) -> None:
        body, ctype = REQUESTS[kind]
        # bytes go out as they are (locust's annotation names str only)
        self.client.post("/plan", data=body, headers={"Content-Type": ctype}, name=kind)  # type: ignore[arg-type]

    @task
    def lidar(self) -> None:
        self._plan("lidar")

    @task
    def bev(self) -> None:
        self._plan("bev")

    @task
    def stereo(self) -> None:
        self._plan("stereo")


@events.request.add_listener
def _record(name: str, response_time: float, exception: BaseException | None, **_: Any) -> None:
    _records.append((name, float(response_time), exception is None))


@events.quitting.add_listener
def _dump(**_: Any) -> None:
    out = os.environ.get("IMAGINE_LOAD_OUT")
    if out:
        tmp = Path(out + ".tmp")
        tmp.write_text(json.dumps(_records))
        tmp.replace(out)
