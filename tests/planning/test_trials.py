from __future__ import annotations

import json

import numpy as np
import pytest

from planning.trials import (
    StartMode,
    check_trials_free,
    common_free,
    load_trials,
    sample_trials,
    save_trials,
    sensor_cell,
)


def _free(shape=(60, 50), seed=3) -> np.ndarray:
    return np.random.default_rng(seed).random(shape) > 0.3


def test_common_free_is_free_on_every_map() -> None:
    a = np.zeros((3, 3), bool)
    b = np.zeros((3, 3), bool)
    a[0, 0] = True
    b[2, 2] = True
    free = common_free([a, b])
    assert not free[0, 0] and not free[2, 2] and free.sum() == 7
    with pytest.raises(ValueError, match="shape"):
        common_free([a, np.zeros((2, 3), bool)])


@pytest.mark.parametrize("mode", ["fixed", "random"])
def test_sampling_is_deterministic_and_valid(mode: str) -> None:
    free = _free()
    a = sample_trials(free, 40, mode, seed=7)
    b = sample_trials(free, 40, mode, seed=7)
    c = sample_trials(free, 40, mode, seed=8)
    assert a == b and a != c
    assert len(a) == 40 and a.shape == free.shape and a.mode is StartMode(mode)
    for t in a.trials:
        assert t.start != t.goal
        assert free[t.start] and free[t.goal]


def test_modes_use_separate_streams() -> None:
    free = _free()
    fixed = sample_trials(free, 20, "fixed", seed=1)
    rand = sample_trials(free, 20, "random", seed=1)
    assert [t.goal for t in fixed.trials] != [t.goal for t in rand.trials]


def test_fixed_starts_gather_around_the_sensor() -> None:
    free = np.ones((101, 81), bool)
    free[:, :3] = False  # the sensor's own column is not drivable: starts must resample
    ts = sample_trials(free, 200, "fixed", seed=0, sigma=5.0)
    assert ts.center == sensor_cell(free.shape) == (50, 0)
    starts = np.array([t.start for t in ts.trials])
    assert starts[:, 1].min() >= 3
    assert np.abs(starts[:, 0] - 50).max() <= 6 * 5
    assert abs(starts[:, 0].mean() - 50) < 2.0
    goals = np.array([t.goal for t in ts.trials])
    assert goals[:, 1].max() > 60  # goals are uniform, not near the sensor


def test_sampling_errors() -> None:
    free = np.zeros((40, 40), bool)
    free[:, 35:] = True  # far from the sensor at (20, 0)
    with pytest.raises(ValueError, match="no free start"):
        sample_trials(free, 3, "fixed", seed=0, sigma=2.0, max_draws=500)
    with pytest.raises(ValueError, match="at least 2"):
        sample_trials(np.zeros((4, 4), bool), 3, "random", seed=0)
    with pytest.raises(ValueError):
        sample_trials(free, 0, "random", seed=0)


def test_json_round_trip_and_checks(tmp_path) -> None:
    free = _free()
    sets = [sample_trials(free, 10, m, seed=5) for m in ("fixed", "random")]
    path = tmp_path / "sub" / "trials.json"
    save_trials(path, sets)
    loaded = load_trials(path)
    assert loaded == {s.mode: s for s in sets}
    check_trials_free(loaded[StartMode.FIXED], free)
    blocked = free.copy()
    t0 = sets[1].trials[0]
    blocked[t0.goal] = False
    with pytest.raises(ValueError, match="random trial 0: goal"):
        check_trials_free(sets[1], blocked)
    with pytest.raises(ValueError, match="grid"):
        check_trials_free(sets[0], free[:10])
    with pytest.raises(ValueError, match="one trial set per start mode"):
        save_trials(path, [sets[0], sets[0]])


def test_load_rejects_other_files(tmp_path) -> None:
    (tmp_path / "a.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a JSON"):
        load_trials(tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps({"sets": []}))
    with pytest.raises(ValueError, match="not a trials file"):
        load_trials(tmp_path / "b.json")
    (tmp_path / "c.json").write_text(
        json.dumps({"format": "planning-trials/1", "sets": [{"mode": "fixed"}]})
    )
    with pytest.raises(ValueError, match="malformed"):
        load_trials(tmp_path / "c.json")
    with pytest.raises(FileNotFoundError):
        load_trials(tmp_path / "missing.json")
