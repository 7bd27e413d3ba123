"""A killed parent takes its pool workers with it: no shard keeps writing after the run is gone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from perception.parallel import Backend, Shard, run_shards

    def slow(path, progress):
        Path(path + ".started").write_text("x")
        time.sleep(6.0)
        Path(path).write_text("late")  # must never happen once the parent is killed
        return 0

    if __name__ == "__main__":
        out = sys.argv[1]
        run_shards([Shard(slow, (f"{out}/a",)), Shard(slow, (f"{out}/b",))],
                   Backend("processes", 2))
    """
)


def test_pool_workers_exit_when_the_parent_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "run.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    deadline = time.monotonic() + 60
    while not ((tmp_path / "a.started").exists() and (tmp_path / "b.started").exists()):
        assert time.monotonic() < deadline, "the workers never started"
        assert proc.poll() is None, "the run ended early"
        time.sleep(0.1)
    children = _children(proc.pid)
    assert children, "the pool's workers run in child processes"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(8.0)  # past the shards' own end
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    alive = [pid for pid in children if _alive(pid)]
    assert not alive, f"processes of the killed run still alive: {alive}"


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
