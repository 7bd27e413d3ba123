"""A bounded worker pool: CPU-bound plans run in threads, off the event loop.

At most ``workers`` jobs run at once and at most ``queue`` more wait; a job beyond that is
refused at once (``PoolFull``, which the app answers with 503 and ``Retry-After``) rather than
queued without bound. numpy, OpenCV, open3d, numba and torch release the GIL in their kernels,
so threads give real parallelism for this work.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["PlanPool", "PoolFull"]

T = TypeVar("T")


class PoolFull(Exception):
    """Every worker is busy and the waiting queue is full."""


class PlanPool:
    """``await pool.run(fn, *args)`` runs ``fn`` in a worker thread, or raises ``PoolFull``."""

    def __init__(self, workers: int, queue: int) -> None:
        if workers < 1 or queue < 0:
            raise ValueError(f"need workers >= 1 and queue >= 0, got {workers}, {queue}")
        self.workers = workers
        self.capacity = workers + queue
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="plan")
        self._lock = threading.Lock()
        self._pending = 0

    @property
    def pending(self) -> int:
        """Jobs running or waiting now."""
        return self._pending

    def _release(self, _: object = None) -> None:
        with self._lock:
            self._pending -= 1

    async def run(self, fn: Callable[..., T], *args: object) -> T:
        with self._lock:
            if self._pending >= self.capacity:
                raise PoolFull(f"{self._pending} plans running or queued (limit {self.capacity})")
            self._pending += 1
        try:
            future = self._executor.submit(fn, *args)
        except BaseException:
            self._release()
            raise
        # The slot frees when the job ends, even if the client has gone away meanwhile.
        future.add_done_callback(self._release)
        return await asyncio.wrap_future(future)

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
