"""Run independent shards (a picklable function and its arguments) serially, on a local
process pool or on Ray: the one executor of ``imagine synth``, ``imagine dataset``,
``imagine stereo-pairs`` and ``imagine reproduce``.

A shard is ``Shard(fn, args)``, called as ``fn(*args, progress=report)`` where ``report(n)``
counts ``n`` units of work done (frames); ``fn`` must be a module-level function (it is
pickled by reference) and the shard must be idempotent: the data commands skip files already
written, so a shard that is retried (Ray retries a task whose worker died) or re-run later
redoes only what is missing. Results come back in shard order, whatever finished first.

Backends (``Backend``, usually from ``backend_for(jobs, ray)``, i.e. ``--jobs`` / ``--ray``):

* ``serial``: in this process (``--jobs 1``, the default);
* ``processes``: a process pool of ``--jobs`` workers, progress through a manager queue;
  ``spawn`` by default (open3d and numba threads do not survive ``fork`` reliably: the synth
  writer), the platform's default where the caller says so (``imagine dataset``);
* ``ray``: Ray tasks (``num_cpus=1`` each). Without an address a local Ray is started for the
  run with ``num_cpus = --jobs`` (default: every core) and stopped after it; with one
  (``auto``, ``HOST:PORT``, ``ray://HOST:10001``) the run connects to that cluster, every node
  of which must have this package installed and see the output folder under the same path
  (a shared file system). Progress per unit through a small counter actor. Ray is imported
  only here, only for this backend (``pip install 'planning-by-imagining[ray]'``).

``session(backend)`` keeps one Ray up over several ``run_shards`` calls (a command with
stages); without it each call starts and stops its own local Ray.

This module imports nothing heavy at import time: the CLI parsers use ``add_backend_arguments``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import multiprocessing as mp
import os
import queue as queue_mod
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Literal

from perception.cli_util import CliError

__all__ = [
    "LOCAL_RAY",
    "RAY_INSTALL_HINT",
    "Backend",
    "Shard",
    "add_backend_arguments",
    "backend_for",
    "run_shards",
    "session",
]

LOCAL_RAY = "local"  # --ray without an address: a Ray started for this run on this machine
RAY_INSTALL_HINT = "--ray needs Ray: pip install 'planning-by-imagining[ray]'"
_RAY_OBJECT_STORE_BYTES = 256 * 2**20  # shards pass configs and small reports, never arrays
_RAY_FLUSH_S = 0.5  # a Ray worker sends its progress at most this often

Progress = Callable[[int], None]
Kind = Literal["serial", "processes", "ray"]


@dataclass(frozen=True)
class Shard:
    """One independent piece of work: ``fn(*args, progress=report)``."""

    fn: Callable[..., Any]
    args: tuple[Any, ...]


@dataclass(frozen=True)
class Backend:
    """Where shards run. ``workers``: processes, local Ray CPUs or (on a Ray cluster) the most
    shards in flight at once (None: as many as the cluster schedules). ``address``: Ray only,
    None for a local Ray started for the run."""

    kind: Kind = "serial"
    workers: int | None = 1
    address: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"--jobs must be >= 1, got {self.workers}")
        if self.kind != "ray" and (self.workers is None or self.address is not None):
            raise ValueError(f"backend {self.kind}: needs a worker count and no address")

    @property
    def parallelism(self) -> int:
        """How many shards can run at once, as far as this machine can tell (a cluster of
        unknown size counts as 2: enough to shard work that has to be split to parallelise)."""
        return self.workers if self.workers is not None else 2

    def threads_per_worker(self) -> int:
        """Threads a shard's own thread pools (the ray caster) should use: all cores in one
        process (0), the cores shared out between local workers, 1 on a cluster (a task holds
        one CPU there)."""
        if self.kind == "serial":
            return 0
        if self.kind == "ray" and self.address is not None:
            return 1
        return max(1, (os.cpu_count() or 1) // self.parallelism)

    def describe(self) -> str:
        if self.kind == "ray":
            where = "local Ray" if self.address is None else f"Ray at {self.address}"
            n = "all cluster CPUs" if self.workers is None else f"{self.workers} workers"
            return f"{where}, {n}"
        return "serial" if self.kind == "serial" else f"{self.workers} processes"


def backend_for(jobs: int | None, ray: str | None = None) -> Backend:
    """The backend of ``--jobs JOBS [--ray [ADDRESS]]``: ``jobs`` None means 1 without Ray,
    every local core with a local Ray and no limit on a cluster. With ``ray``, a CliError
    (one line, how to install it) when Ray is not installed."""
    if jobs is not None and jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if ray is None:
        n = jobs or 1
        return Backend("serial" if n == 1 else "processes", n)
    _import_ray()  # fail before any work starts when Ray is not installed
    if ray == LOCAL_RAY:
        return Backend("ray", jobs or os.cpu_count() or 1)
    return Backend("ray", jobs, ray)


def add_backend_arguments(p: argparse.ArgumentParser, unit: str) -> None:
    """``--jobs N`` and ``--ray [ADDRESS]`` on a subcommand's parser; ``unit`` names what a
    worker takes at a time (e.g. "sequences or frame ranges")."""
    p.add_argument(
        "--jobs", type=int, default=None,
        help=f"workers taking {unit} in parallel (default 1; with --ray: every local core, or "
        "the whole cluster)",
    )  # fmt: skip
    p.add_argument(
        "--ray", nargs="?", const=LOCAL_RAY, default=None, metavar="ADDRESS",
        help="run the shards as Ray tasks: without ADDRESS on a local Ray started for the run "
        "(--jobs CPUs), with one (auto, HOST:PORT, ray://HOST:10001) on that cluster, whose "
        "nodes must see --out under the same path; needs the [ray] extra",
    )  # fmt: skip


def run_shards(
    shards: Sequence[Shard],
    backend: Backend = Backend(),
    progress: Progress | None = None,
    start_method: str | None = "spawn",
) -> list[Any]:
    """Run ``shards`` on ``backend``; ``progress(n)`` is called in this process as units finish.
    Returns the results in shard order; the first shard that fails stops the run (shards not
    yet started are cancelled) and its exception is raised here. ``start_method``: the process
    pool's (None: the platform's default, ``fork`` on Linux before Python 3.14)."""
    report = progress if progress is not None else _ignore
    if not shards:
        return []
    if backend.kind == "serial" or (backend.kind == "processes" and len(shards) == 1):
        return [s.fn(*s.args, progress=report) for s in shards]
    if backend.kind == "processes":
        assert backend.workers is not None
        return _run_processes(shards, backend.workers, report, start_method)
    return _run_ray(shards, backend, report)


def _ignore(n: int) -> None:
    pass


@contextlib.contextmanager
def session(backend: Backend) -> Iterator[None]:
    """Keep ``backend``'s Ray up across several ``run_shards`` calls (a command with stages,
    e.g. ``imagine reproduce``): started here, stopped on exit; nothing for other backends."""
    if backend.kind != "ray":
        yield
        return
    with _ray_session(backend):
        yield


# -- process pool --------------------------------------------------------------------------


_PROGRESS_QUEUE: Any = None  # set in each pool worker by _init_worker


def _init_worker(parent: int, progress_queue: Any, poll_s: float = 1.0) -> None:
    """Pool-worker initializer: keep the progress queue, and end this worker once its parent
    process is gone. A killed ``imagine synth`` would otherwise leave its workers finishing
    their shards into the output folder, behind the back of the next run."""
    import threading

    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _pool_call(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    return fn(*args, progress=_PROGRESS_QUEUE.put)


def _run_processes(
    shards: Sequence[Shard], workers: int, report: Progress, start_method: str | None
) -> list[Any]:
    ctx = mp.get_context(start_method)
    # A plain queue handed to the workers at their start (no manager process, which would
    # outlive a killed parent).
    q = ctx.Queue()
    with ProcessPoolExecutor(max_workers=min(workers, len(shards)), mp_context=ctx,
                             initializer=_init_worker, initargs=(os.getpid(), q)) as pool:  # fmt: skip
        futures: list[Future[Any]] = [pool.submit(_pool_call, s.fn, s.args) for s in shards]
        pending: set[Future[Any]] = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_EXCEPTION)
            _drain(q, report)
            errors = [exc for fu in done if (exc := fu.exception()) is not None]
            if errors:
                for fu in pending:
                    fu.cancel()
                raise errors[0]
    # The workers have exited, so everything they put is in the queue's pipe.
    _drain(q, report)
    q.close()
    return [fu.result() for fu in futures]


def _drain(q: Any, report: Progress) -> None:
    with contextlib.suppress(queue_mod.Empty):
        while True:
            report(q.get_nowait())


# -- Ray -----------------------------------------------------------------------------------


def _import_ray() -> Any:
    """The ``ray`` module, or a one-line CliError saying how to install it."""
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise CliError(RAY_INSTALL_HINT) from None


class _Counter:
    """The Ray actor that collects progress units from the workers (the driver polls it)."""

    def __init__(self) -> None:
        self.n = 0

    def add(self, n: int) -> None:
        self.n += n

    def take(self) -> int:
        n, self.n = self.n, 0
        return n


class _RayReporter:
    """A Ray worker's ``progress``: batches units, sends them at most every _RAY_FLUSH_S."""

    def __init__(self, counter: Any) -> None:
        self.counter, self.n, self.last = counter, 0, time.monotonic()

    def __call__(self, n: int) -> None:
        self.n += n
        if time.monotonic() - self.last >= _RAY_FLUSH_S:
            self.flush(wait=False)

    def flush(self, wait: bool) -> None:
        if self.n:
            ref = self.counter.add.remote(self.n)
            self.n, self.last = 0, time.monotonic()
            if wait:  # the units are counted before the task's result is seen
                _import_ray().get(ref)


def _ray_call(fn: Callable[..., Any], args: tuple[Any, ...], counter: Any) -> Any:
    reporter = _RayReporter(counter)
    try:
        return fn(*args, progress=reporter)
    finally:
        reporter.flush(wait=True)


@contextlib.contextmanager
def _ray_session(backend: Backend) -> Iterator[Any]:
    """``ray`` initialised for ``backend``: a Ray already initialised in this process is used
    as it is; otherwise the local one (or the connection) is started here and stopped after."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    quiet: dict[str, Any] = {"logging_level": logging.WARNING, "include_dashboard": False}
    try:
        if backend.address is None:
            # Ray runs its workers at nice 15 by default: on a shared machine that made shards
            # 14-24 % slower than in a process pool; 0 keeps the command's own niceness.
            ray.init(
                address="local", num_cpus=backend.workers,
                object_store_memory=_RAY_OBJECT_STORE_BYTES,
                _system_config={"worker_niceness": 0}, **quiet,
            )  # fmt: skip
        else:
            ray.init(address=backend.address, **quiet)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = backend.address or "a local Ray"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"--ray {where}: could not start or reach Ray ({first})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _run_ray(shards: Sequence[Shard], backend: Backend, report: Progress) -> list[Any]:
    with _ray_session(backend) as ray:
        counter = ray.remote(num_cpus=0)(_Counter).remote()
        task = ray.remote(num_cpus=1)(_ray_call)
        limit = backend.workers or len(shards)
        refs: dict[Any, int] = {}  # in flight: object ref -> shard index
        results: list[Any] = [None] * len(shards)
        todo = list(range(len(shards)))[::-1]
        polled = time.monotonic()
        try:
            while todo or refs:
                while todo and len(refs) < limit:
                    i = todo.pop()
                    refs[task.remote(shards[i].fn, shards[i].args, counter)] = i
                done, rest = ray.wait(list(refs), num_returns=1, timeout=_RAY_FLUSH_S / 2)
                if done and rest:  # and every other one finished by now
                    done += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
                for ref in done:
                    results[refs.pop(ref)] = _ray_result(ray, ref)
                if time.monotonic() - polled >= _RAY_FLUSH_S / 2:
                    polled = time.monotonic()
                    if n := ray.get(counter.take.remote()):
                        report(n)
        except BaseException:
            for ref in refs:
                with contextlib.suppress(Exception):
                    ray.cancel(ref)
            raise
        if n := ray.get(counter.take.remote()):
            report(n)
        return results


def _ray_result(ray: Any, ref: Any) -> Any:
    """``ray.get(ref)``, a failed task's own exception raised as it is (one line in the CLI)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise
