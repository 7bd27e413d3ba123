"""perception.parallel: shards run serially, on a process pool and on Ray give the same results
in shard order with every unit of progress counted; a failing shard's own error comes back;
``imagine dataset --ray`` writes the same pairs as the serial run. The Ray tests share one
local Ray (2 CPUs) and are skipped when Ray is not installed (the dev extra installs it)."""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from perception.cli_util import CliError
from perception.dataset import build_dataset
from perception.parallel import (
    LOCAL_RAY,
    RAY_INSTALL_HINT,
    Backend,
    Shard,
    add_backend_arguments,
    backend_for,
    run_shards,
)
from tests.perception.test_dataset import _cli as dataset_cli
from tests.perception.test_dataset import make_sequence

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (the [ray] extra)")


def square(x: int, units: int, progress: Callable[[int], None]) -> tuple[int, int]:
    for _ in range(units):
        progress(1)
    return x * x, os.getpid()


def fail_on_three(x: int, progress: Callable[[int], None]) -> int:
    if x == 3:
        raise ValueError("shard 3 is broken")
    progress(1)
    return x


def shards(n: int = 6) -> list[Shard]:
    return [Shard(square, (i, i + 1)) for i in range(n)]


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """One local Ray for the module's Ray tests (run_shards uses an initialised Ray as it is)."""
    if not HAVE_RAY:
        pytest.skip("ray is not installed (the [ray] extra)")
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning",
             object_store_memory=100 * 2**20)  # fmt: skip
    try:
        yield
    finally:
        ray.shutdown()


def test_backend_for() -> None:
    assert backend_for(None) == Backend("serial", 1)
    assert backend_for(1) == Backend("serial", 1)
    assert backend_for(3) == Backend("processes", 3)
    with pytest.raises(ValueError, match="--jobs"):
        backend_for(0)
    assert Backend("processes", 3).threads_per_worker() == max(1, (os.cpu_count() or 1) // 3)
    assert Backend("serial").threads_per_worker() == 0
    assert Backend("ray", None, "auto").threads_per_worker() == 1
    assert Backend("ray", None, "auto").parallelism == 2
    with pytest.raises(ValueError):
        Backend("processes", None)


@needs_ray
def test_backend_for_ray() -> None:
    assert backend_for(2, LOCAL_RAY) == Backend("ray", 2)
    assert backend_for(None, LOCAL_RAY) == Backend("ray", os.cpu_count() or 1)
    assert backend_for(None, "ray://head:10001") == Backend("ray", None, "ray://head:10001")
    assert "Ray at ray://head:10001" in backend_for(None, "ray://head:10001").describe()


def test_missing_ray_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(CliError, match=r"pip install 'planning-by-imagining\[ray\]'"):
        backend_for(2, LOCAL_RAY)
    with pytest.raises(CliError) as info:
        run_shards(shards(2), Backend("ray", 2))
    assert str(info.value) == RAY_INSTALL_HINT


def test_cli_arguments() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_backend_arguments(p, "things")
    assert (p.parse_args([]).jobs, p.parse_args([]).ray) == (None, None)
    assert p.parse_args(["--ray"]).ray == LOCAL_RAY
    assert p.parse_args(["--ray", "auto", "--jobs", "4"]).ray == "auto"


def run_with_progress(backend: Backend, work: list[Shard]) -> tuple[list[int], int]:
    seen: list[int] = []
    results = run_shards(work, backend, progress=seen.append)
    return [r[0] for r in results], sum(seen)


def test_serial_and_processes_agree() -> None:
    expected = ([i * i for i in range(6)], sum(range(1, 7)))
    assert run_with_progress(Backend("serial"), shards()) == expected
    assert run_with_progress(Backend("processes", 2), shards()) == expected
    results = run_shards(shards(), Backend("processes", 2))
    assert os.getpid() not in {pid for _, pid in results}
    assert run_shards([], Backend("processes", 2)) == []


def test_a_failing_shard_raises_its_error() -> None:
    work = [Shard(fail_on_three, (i,)) for i in range(5)]
    for backend in (Backend("serial"), Backend("processes", 2)):
        with pytest.raises(ValueError, match="shard 3 is broken"):
            run_shards(work, backend)


@needs_ray
def test_ray_agrees_and_counts_progress(local_ray: None) -> None:
    expected = ([i * i for i in range(6)], sum(range(1, 7)))
    assert run_with_progress(Backend("ray", 2), shards()) == expected
    assert run_with_progress(Backend("ray", 1), shards()) == expected  # one in flight at a time
    work = [Shard(fail_on_three, (i,)) for i in range(5)]
    with pytest.raises(ValueError, match="shard 3 is broken") as info:
        run_shards(work, Backend("ray", 2))
    assert str(info.value) == "shard 3 is broken"  # the task's own error, not Ray's wrapper


def pair_files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.npz")) if p.is_file()
    }


def test_dataset_processes_match_serial(tmp_path: Path) -> None:
    for name in ("00", "01"):
        make_sequence(tmp_path / "kitti", name, frames=11)
    a = build_dataset(tmp_path / "kitti", ["00", "01"], tmp_path / "a", progress=False)
    b = build_dataset(tmp_path / "kitti", ["00", "01"], tmp_path / "b", progress=False,
                      backend=Backend("processes", 2))  # fmt: skip
    assert pair_files(tmp_path / "a") == pair_files(tmp_path / "b") != {}
    assert a.to_dict() == b.to_dict()
    assert (tmp_path / "a" / "summary.json").read_bytes() == (
        tmp_path / "b" / "summary.json"
    ).read_bytes()


@needs_ray
def test_dataset_ray_matches_serial_and_resumes(tmp_path: Path, local_ray: None) -> None:
    for name in ("00", "01"):
        make_sequence(tmp_path / "kitti", name, frames=11)
    (tmp_path / "kitti" / "sequences" / "01" / "labels" / "000005.label").unlink()
    a = build_dataset(tmp_path / "kitti", ["00", "01"], tmp_path / "a", progress=False)
    b = build_dataset(tmp_path / "kitti", ["00", "01"], tmp_path / "b", progress=False,
                      backend=Backend("ray", 2))  # fmt: skip
    assert pair_files(tmp_path / "a") == pair_files(tmp_path / "b") != {}
    assert a.to_dict() == b.to_dict() and b.count("missing") == 1
    again = build_dataset(tmp_path / "kitti", ["00", "01"], tmp_path / "b", progress=False,
                          backend=Backend("ray", 2))  # fmt: skip
    assert again.count("written") == 0 and again.count("existing") == 5
    assert pair_files(tmp_path / "a") == pair_files(tmp_path / "b")


def test_cli_without_ray_says_how_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)
    make_sequence(tmp_path / "kitti", frames=6)
    argv = ["--root", str(tmp_path / "kitti"), "--sequences", "00", "--out", str(tmp_path / "o")]
    assert main(["dataset", *argv, "--ray"]) == 2
    assert main(["synth", "--out", str(tmp_path / "s"), "--ray", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("pip install 'planning-by-imagining[ray]'" in line for line in err)
    assert not (tmp_path / "o").exists() and not (tmp_path / "s").exists()  # nothing started


@needs_ray
def test_cli_dataset_ray(tmp_path: Path, local_ray: None, capsys: pytest.CaptureFixture) -> None:
    make_sequence(tmp_path / "kitti", frames=11)
    argv = ["dataset", "--root", str(tmp_path / "kitti"), "--sequences", "00", "--quiet"]
    for out, extra in (("a", []), ("b", ["--ray", "--jobs", "2"])):
        args = dataset_cli([*argv, "--out", str(tmp_path / out), *extra])
        assert args.func(args) == 0
        assert "3 pairs written" in capsys.readouterr().out
    assert pair_files(tmp_path / "a") == pair_files(tmp_path / "b")
