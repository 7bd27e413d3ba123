"""The simulator's planner options (A*, D* Lite, Theta*) and ``eval-planning --planner``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import planning.simulate as sim
from planning.astar import astar_search, path_cost
from planning.cli import PLANNER_CHOICES
from planning.dstar_lite import DStarLite
from planning.simulate import PLANNER_NAMES, Outcome, Planner, SimConfig, simulate
from planning.theta_star import drive_cells, line_of_sight, path_length, theta_star
from service.cli import main
from tests.planning.test_theta_star import segment_meets_square

Cell = tuple[int, int]
CELL_M = 0.2  # the project's BEV cell (perception.grid.GridSpec.resolution)
PLANNERS = list(Planner)


def _check_drive(path: tuple[Cell, ...], gt: np.ndarray, corner_cutting: bool) -> None:
    """One legal 8-connected move per step, never into a ground-truth obstacle."""
    p = np.asarray(path)
    assert not gt[p[:, 0], p[:, 1]].any()
    d = np.abs(np.diff(p, axis=0))
    assert (d.max(axis=1) == 1).all()
    if not corner_cutting:
        for (r0, c0), (r1, c1) in zip(path[:-1], path[1:], strict=True):
            if r0 != r1 and c0 != c1:
                assert not gt[r1, c0] and not gt[r0, c1]


def _corridor() -> tuple[np.ndarray, Cell, Cell]:
    """11 x 40 corridor; a wall across it at col 20 leaves a gap at rows 8-9."""
    gt = np.zeros((11, 40), bool)
    gt[0, :] = gt[10, :] = True
    gt[:8, 20] = True
    return gt, (2, 2), (2, 37)


def _random_map(seed: int, shape=(40, 50), density=0.2) -> tuple[np.ndarray, Cell, Cell]:
    """A random obstacle grid with start and goal connected with and without corner cutting."""
    rng = np.random.default_rng(seed)
    while True:
        gt = rng.random(shape) < density
        start = (int(rng.integers(shape[0])), int(rng.integers(shape[1])))
        goal = (int(rng.integers(shape[0])), int(rng.integers(shape[1])))
        gt[start] = gt[goal] = False
        if start != goal and astar_search(gt, start, goal, corner_cutting=False).path:
            return gt, start, goal


def test_planner_config() -> None:
    assert SimConfig().planner is Planner.ASTAR
    assert SimConfig(planner="dstar").planner is Planner.DSTAR  # the value is accepted
    assert SimConfig(planner=Planner.THETA).planner is Planner.THETA
    with pytest.raises(ValueError, match="planner must be one of astar, dstar, theta"):
        SimConfig(planner="rrt")
    # The CLI spells the choices out (no numba import to build the parser): they must agree.
    assert tuple(p.value for p in Planner) == PLANNER_CHOICES
    assert set(PLANNER_NAMES) == set(Planner)


@pytest.mark.parametrize("planner", PLANNERS)
@pytest.mark.parametrize("corner_cutting", [True, False])
def test_each_planner_reaches_the_goal_past_obstacles_found_while_driving(
    planner: Planner, corner_cutting: bool
) -> None:
    gt, start, goal = _corridor()
    belief = np.zeros_like(gt)  # the wall is unknown: found on the way
    cfg = SimConfig(sensor_range=5, sense_every=1, corner_cutting=corner_cutting, planner=planner)
    res = simulate(belief, gt, start, goal, cfg)
    assert res.outcome is Outcome.REACHED
    assert res.path[0] == start and res.path[-1] == goal and res.moves == len(res.path) - 1
    assert res.replans >= 1 and len(res.discovered) > 0
    assert all(gt[c] for c in res.discovered)
    _check_drive(res.path, gt, corner_cutting)
    assert any(r >= 8 for r, c in res.path if c == 20)  # through the gap
    assert res.expansions > 0
    assert res.to_dict()["expansions"] == res.expansions
    if planner is Planner.THETA:
        poly = res.polyline
        assert poly[0] == start and poly[-1] == goal
        # Every vertex of the straight-line route is a driven cell, in order.
        idx = [res.path.index(v) for v in poly]
        assert idx == sorted(idx)
        assert res.length <= path_length(res.path) + 1e-9
        assert len(poly) < len(res.path)  # straight segments, not cell by cell
    else:
        assert res.polyline is None
        assert res.length == pytest.approx(path_cost(res.path))


@pytest.mark.parametrize("seed", range(6))
def test_random_maps_sensed_on_the_way(seed: int) -> None:
    gt, start, goal = _random_map(seed, density=0.15)
    belief = np.zeros_like(gt)
    for planner in PLANNERS:
        res = simulate(belief, gt, start, goal, SimConfig(sensor_range=6, planner=planner))
        assert res.outcome is Outcome.REACHED, planner
        _check_drive(res.path, gt, True)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("corner_cutting", [True, False])
def test_dstar_drives_as_short_as_astar_on_a_known_static_map(seed, corner_cutting) -> None:
    gt, start, goal = _random_map(seed)
    cfg = {"sensor_range": 5.0, "corner_cutting": corner_cutting}
    a = simulate(gt, gt, start, goal, SimConfig(**cfg))
    d = simulate(gt, gt, start, goal, SimConfig(**cfg, planner="dstar"))
    assert a.reached and d.reached and a.replans == d.replans == 0
    ref = astar_search(gt, start, goal, corner_cutting=corner_cutting).cost
    assert a.length == pytest.approx(ref, abs=1e-9)
    assert d.length == pytest.approx(ref, abs=1e-9)
    # 8-connected unit costs: equal cost means equal straight and diagonal counts.
    assert d.moves == a.moves


@pytest.mark.parametrize("seed", range(6))
def test_dstar_with_cell_costs_matches_astar_on_a_known_static_map(seed: int) -> None:
    gt, start, goal = _random_map(seed, density=0.15)
    rng = np.random.default_rng(100 + seed)
    cost = rng.choice(np.array([1.0, 2.0, 5.0]), size=gt.shape)
    cfg = SimConfig(sensor_range=1.5)  # sees only its 8 neighbours
    a = simulate(gt, gt, start, goal, cfg, cell_cost=cost)
    d = simulate(gt, gt, start, goal, SimConfig(sensor_range=1.5, planner="dstar"), cell_cost=cost)
    assert a.reached and d.reached and a.replans == d.replans == 0
    # The plan is made after the first sense, which sets the start's free neighbours to cost 1.
    seen = cost.copy()
    r, c = start
    box = (slice(max(0, r - 1), r + 2), slice(max(0, c - 1), c + 2))
    seen[box] = np.where(gt[box], seen[box], 1.0)
    ref = astar_search(gt, start, goal, cell_cost=seen).cost
    assert path_cost(a.path, seen) == pytest.approx(ref, rel=1e-9)
    assert path_cost(d.path, seen) == pytest.approx(ref, rel=1e-9)


class _CheckedDStar(DStarLite):
    """D* Lite that counts its instances and checks every plan against A* from scratch."""

    made = 0
    plans_checked = 0

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        type(self).made += 1

    def search(self, start=None):
        got = super().search(start)
        # Same belief, same costs, from scratch (the simulator always passes the robot's cell).
        ref = astar_search(self.occupied, start, self.goal, cell_cost=self.cell_cost)
        assert (got.path is None) == (ref.path is None)
        if ref.path is not None:
            assert got.cost == pytest.approx(ref.cost, rel=1e-9)
        type(self).plans_checked += 1
        return got


@pytest.mark.parametrize("with_cost", [False, True])
def test_dstar_keeps_one_planner_per_trial_and_matches_astar_on_every_replan(
    monkeypatch, with_cost: bool
) -> None:
    monkeypatch.setattr(_CheckedDStar, "made", 0)
    monkeypatch.setattr(_CheckedDStar, "plans_checked", 0)
    monkeypatch.setattr(sim, "DStarLite", _CheckedDStar)
    gt, start, goal = _random_map(3, shape=(60, 60), density=0.2)
    cost = None
    if with_cost:
        cost = np.random.default_rng(7).choice(np.array([1.0, 1.5, 3.0]), size=gt.shape)
    res = simulate(
        np.zeros_like(gt),
        gt,
        start,
        goal,
        SimConfig(sensor_range=8, planner="dstar"),
        cell_cost=cost,
    )
    assert res.reached and res.replans >= 2
    assert _CheckedDStar.made == 1  # the search state is reused across the replans
    assert _CheckedDStar.plans_checked == res.replans + 1


def test_dstar_update_costs_matches_astar_from_scratch() -> None:
    rng = np.random.default_rng(5)
    for _ in range(30):
        gt, start, goal = _random_map(int(rng.integers(1 << 30)), shape=(20, 25), density=0.2)
        cost = rng.choice(np.array([1.0, 2.0, 4.0]), size=gt.shape)
        cc = bool(rng.random() < 0.5)
        planner = DStarLite(gt, goal, corner_cutting=cc, cell_cost=cost)
        planner.plan(start)
        for _ in range(4):
            k = int(rng.integers(1, 30))
            cells = np.stack([rng.integers(0, 20, k), rng.integers(0, 25, k)], axis=1)
            values = rng.choice(np.array([1.0, 1.5, 3.0, 8.0]), size=k)
            planner.update_costs(cells, values)
            cost[cells[:, 0], cells[:, 1]] = values  # later entries win, as in update_costs
            got = planner.search(start)
            ref = astar_search(gt, start, goal, corner_cutting=cc, cell_cost=cost)
            assert (got.path is None) == (ref.path is None)  # cc off may cut the goal off
            assert got.cost == pytest.approx(ref.cost, rel=1e-9)
            if ref.path is not None:
                assert path_cost(got.path, cost) == pytest.approx(ref.cost, rel=1e-9)
        assert np.array_equal(planner.cell_cost, cost)
        # The grid form diffs against the planner's own costs.
        new = cost.copy()
        new[gt] = 2.0
        n = int((new != cost).sum())
        assert planner.update_cost_grid(new) == n
        assert planner.search(start).cost == pytest.approx(
            astar_search(gt, start, goal, corner_cutting=cc, cell_cost=new).cost, rel=1e-9
        )


def test_dstar_update_costs_refuses_what_it_cannot_do() -> None:
    occ = np.zeros((5, 5), bool)
    with pytest.raises(ValueError, match="without cell_cost"):
        DStarLite(occ, (4, 4)).update_costs([(1, 1)], 2.0)
    planner = DStarLite(occ, (4, 4), cell_cost=np.full((5, 5), 2.0))
    assert planner.min_cost == 2.0
    with pytest.raises(ValueError, match="below the planner's smallest cell cost"):
        planner.update_costs([(1, 1)], 1.0)
    with pytest.raises(ValueError, match="finite"):
        planner.update_costs([(1, 1)], math.inf)
    with pytest.raises(ValueError, match="outside the grid"):
        planner.update_costs([(5, 1)], 3.0)
    # A copy does not share the costs.
    other = planner.copy()
    other.update_costs([(2, 2)], 9.0)
    assert planner.cell_cost[2, 2] == 2.0 and other.cell_cost[2, 2] == 9.0


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("corner_cutting", [True, False])
def test_theta_never_drives_longer_in_metres_than_astar_on_a_known_static_map(
    seed: int, corner_cutting: bool
) -> None:
    gt, start, goal = _random_map(seed, density=0.25)
    cfg = {"corner_cutting": corner_cutting, "sensor_range": 10.0}
    a = simulate(gt, gt, start, goal, SimConfig(**cfg))
    t = simulate(gt, gt, start, goal, SimConfig(**cfg, planner="theta"))
    assert a.reached and t.reached and t.replans == 0
    _check_drive(t.path, gt, corner_cutting)
    assert t.length * CELL_M <= a.length * CELL_M + 1e-9
    plan = theta_star(gt, start, goal, corner_cutting=corner_cutting)
    assert t.polyline == tuple(plan.waypoints)
    assert t.length == pytest.approx(plan.length)
    for u, v in zip(t.polyline[:-1], t.polyline[1:], strict=True):
        assert line_of_sight(gt, u, v, corner_cutting=corner_cutting)


def test_theta_refuses_cell_costs() -> None:
    gt, start, goal = _corridor()
    with pytest.raises(ValueError, match="Theta\\* planner cannot plan with cell costs"):
        simulate(gt, gt, start, goal, SimConfig(planner="theta"), cell_cost=np.ones(gt.shape))


def test_drive_cells_in_the_open_take_the_fewest_moves_along_the_segment() -> None:
    occ = np.zeros((25, 30), bool)
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = (int(rng.integers(25)), int(rng.integers(30)))
        b = (int(rng.integers(25)), int(rng.integers(30)))
        cells = drive_cells(occ, [a, b])
        assert cells[0] == a and cells[-1] == b
        assert len(cells) - 1 == max(abs(a[0] - b[0]), abs(a[1] - b[1]))
        for u, v in zip(cells[:-1], cells[1:], strict=True):
            assert max(abs(u[0] - v[0]), abs(u[1] - v[1])) == 1
        # Every driven cell is one the segment crosses.
        assert all(segment_meets_square(a, b, c, open_square=True) or c in (a, b) for c in cells)


def test_drive_cells_respect_the_corner_rule() -> None:
    # The segment (0, 0) -> (2, 4) crosses (0, 1) then (1, 1); without corner cutting the
    # diagonal (0, 0) -> (1, 1) is not allowed past the obstacle (1, 0).
    occ = np.zeros((3, 5), bool)
    occ[1, 0] = True
    assert line_of_sight(occ, (0, 0), (2, 4), corner_cutting=False)
    strict = drive_cells(occ, [(0, 0), (2, 4)], corner_cutting=False)
    assert strict[:3] == [(0, 0), (0, 1), (1, 2)]  # the straight move first, then diagonals
    for (r0, c0), (r1, c1) in zip(strict[:-1], strict[1:], strict=True):
        if r0 != r1 and c0 != c1:
            assert not occ[r1, c0] and not occ[r0, c1]
    assert drive_cells(occ, [(0, 0), (2, 4)])[:2] == [(0, 0), (1, 1)]
    with pytest.raises(ValueError, match="do not see each other"):
        drive_cells(occ, [(2, 0), (0, 0)])


# -- eval-planning --planner ----------------------------------------------------------------------


def _demo_args(tmp_path, name: str, *extra: str) -> list[str]:
    return [
        "eval-planning", "--demo", "--trials", "3", "--start", "random", "--seed", "2",
        "--no-progress", "--out", str(tmp_path / name), *extra,
    ]  # fmt: skip


def test_cli_planner_flag_reaches_the_simulator(tmp_path, capsys, monkeypatch) -> None:
    calls: dict[str, int] = {"dstar": 0, "theta": 0}
    real_theta = sim.theta_star

    class Counting(DStarLite):
        def search(self, start=None):
            calls["dstar"] += 1
            return super().search(start)

    def counting_theta(*args, **kwargs):
        calls["theta"] += 1
        return real_theta(*args, **kwargs)

    monkeypatch.setattr(sim, "DStarLite", Counting)
    monkeypatch.setattr(sim, "theta_star", counting_theta)

    assert main(_demo_args(tmp_path, "a")) == 0
    assert calls == {"dstar": 0, "theta": 0}  # the default is A*
    assert "planner" not in capsys.readouterr().out.splitlines()[0]  # default header unchanged

    assert main(_demo_args(tmp_path, "d", "--planner", "dstar")) == 0
    printed = capsys.readouterr().out
    assert calls["dstar"] >= 9 and calls["theta"] == 0  # 3 trials x 3 maps, plus replans
    assert "; planner D* Lite." in printed.splitlines()[0]
    assert "where D* Lite found no path" in printed
    doc = json.loads((tmp_path / "d" / "results.json").read_text())
    assert doc["config"]["planner"] == "dstar"
    a = json.loads((tmp_path / "a" / "results.json").read_text())
    # Same path costs as A* where nothing is discovered: the GT column.
    for ra, rd in zip(a["modes"]["random"]["trials"]["GT"], doc["modes"]["random"]["trials"]["GT"],
                      strict=True):  # fmt: skip
        assert rd["length_cells"] == pytest.approx(ra["length_cells"], abs=1e-6)

    assert main(_demo_args(tmp_path, "t", "--planner", "theta", "--imagined", "walls")) == 0
    capsys.readouterr()
    assert calls["theta"] >= 9
    doc = json.loads((tmp_path / "t" / "results.json").read_text())
    assert doc["config"]["planner"] == "theta"
    assert all(r["outcome"] == "reached" for r in doc["modes"]["random"]["trials"]["GT"])


def test_cli_theta_with_imagined_costs_is_a_one_line_error(tmp_path, capsys) -> None:
    rc = main(_demo_args(tmp_path, "x", "--planner", "theta"))
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1
    assert err.startswith("imagine eval-planning: error: --planner theta")
    assert "--imagined walls" in err and "nearest-fill" in err
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_cli_unknown_planner_and_help(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["eval-planning", "--demo", "--planner", "rrt", "--out", "o"])
    assert exc.value.code == 2
    assert "invalid choice: 'rrt'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval-planning", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--planner {astar,dstar,theta}" in help_text
    assert "default, the method's" in help_text
