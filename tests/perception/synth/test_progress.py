"""The synth writer's progress: one step per frame and VOXEL_FRAME_STEPS per voxel frame, so
the bar covers the voxel truth (written last, when the windows' scans are in) and ends at its
total, also on a resumed run and for a finished shard."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import pytest

from perception.synth.writer import (
    STEREO_FRAME_STEPS,
    VOXEL_FRAME_STEPS,
    generate,
    generate_sequence,
    progress_steps,
)
from tests.perception.synth.test_writer import CFG, toy_world


def test_progress_steps() -> None:
    # 11 frames, voxel frames (and stereo pairs) 0, 5, 10
    per_voxel_frame = VOXEL_FRAME_STEPS + STEREO_FRAME_STEPS
    assert progress_steps(CFG, range(11)) == 11 + 3 * per_voxel_frame
    assert progress_steps(CFG, range(1, 5)) == 4
    assert progress_steps(CFG, range(5, 11)) == 6 + 2 * per_voxel_frame
    assert progress_steps(CFG, range(3, 3)) == 0
    no_stereo = dataclasses.replace(CFG, stereo=False)
    assert progress_steps(no_stereo, range(11)) == 11 + 3 * VOXEL_FRAME_STEPS
    every = dataclasses.replace(CFG, stereo_every_frame=True)
    assert progress_steps(every, range(11)) == 11 * (1 + STEREO_FRAME_STEPS) + 3 * VOXEL_FRAME_STEPS


def test_voxel_frames_are_counted_and_resume_ends_at_the_total(tmp_path: Path) -> None:
    ticks: list[int] = []
    generate_sequence(tmp_path, 4, CFG, make_world=toy_world, progress=ticks.append)
    total = progress_steps(CFG, range(11))
    assert sum(ticks) == total
    assert ticks.count(VOXEL_FRAME_STEPS) == 3 and ticks.count(1) == 8
    assert ticks.count(1 + STEREO_FRAME_STEPS) == 3
    # the last voxel frames come after the last frame's step: the bar is not full before them
    assert ticks[-1] == VOXEL_FRAME_STEPS

    d = tmp_path / "sequences" / "04"
    (d / "voxels" / "000005.label").unlink()
    ticks.clear()
    generate_sequence(tmp_path, 4, CFG, make_world=toy_world, progress=ticks.append)
    # the two voxel frames on disk at once, the one rewritten when its window is in
    assert ticks[0] == 2 * VOXEL_FRAME_STEPS and sum(ticks) == total

    ticks.clear()
    generate_sequence(tmp_path, 4, CFG, make_world=toy_world, progress=ticks.append,
                      frames=range(5, 11))  # fmt: skip
    assert sum(ticks) == progress_steps(CFG, range(5, 11))


class _Bar:
    """A stand-in for tqdm that records its total and updates."""

    made: list[_Bar] = []

    def __init__(self, total: int = 0, **kwargs: Any) -> None:
        self.total, self.n, self.kwargs = total, 0, kwargs
        _Bar.made.append(self)

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        pass


@pytest.mark.parametrize("jobs", [1, 2])
def test_the_bar_ends_at_its_total(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, jobs: int
) -> None:
    import tqdm

    monkeypatch.setattr(tqdm, "tqdm", _Bar)
    _Bar.made.clear()
    out = tmp_path / "s"
    generate(out, CFG, [4], jobs=jobs, make_world=toy_world)  # jobs 2: two frame ranges
    (bar,) = _Bar.made
    assert bar.total == progress_steps(CFG, range(11)) and bar.n == bar.total
    assert bar.kwargs["unit"] == "step"
    # a resumed run (the left images gone) ends at the same total
    shutil.rmtree(out / "sequences" / "04" / "image_2")
    generate(out, CFG, [4], jobs=1, make_world=toy_world)
    assert _Bar.made[-1].n == _Bar.made[-1].total == bar.total
