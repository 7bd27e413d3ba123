"""The bounded pool: at most workers + queue jobs in flight, the rest refused at once."""

from __future__ import annotations

import asyncio
import threading

import pytest

from service.worker import PlanPool, PoolFull


def test_pool_refuses_beyond_capacity_and_frees_slots() -> None:
    pool = PlanPool(workers=1, queue=1)
    gate = threading.Event()

    async def scenario() -> list[int]:
        first = asyncio.ensure_future(pool.run(lambda: gate.wait(5) and 1))
        second = asyncio.ensure_future(pool.run(lambda: 2))  # waits in the queue
        await asyncio.sleep(0.05)
        assert pool.pending == 2
        with pytest.raises(PoolFull):
            await pool.run(lambda: 3)
        gate.set()
        done = [await first, await second]
        assert pool.pending == 0
        done.append(await pool.run(lambda: 4))
        return done

    try:
        assert asyncio.run(scenario()) == [1, 2, 4]
    finally:
        pool.shutdown()


def test_pool_releases_the_slot_when_a_job_fails() -> None:
    pool = PlanPool(workers=1, queue=0)

    def boom() -> None:
        raise RuntimeError("job failed")

    async def scenario() -> int:
        with pytest.raises(RuntimeError, match="job failed"):
            await pool.run(boom)
        return await pool.run(lambda: 7)

    try:
        assert asyncio.run(scenario()) == 7
    finally:
        pool.shutdown()


def test_pool_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError):
        PlanPool(workers=0, queue=1)
