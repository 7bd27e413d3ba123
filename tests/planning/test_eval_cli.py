from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from perception.atomic import atomic_save_npz
from perception.inpainting.infer import default_weights
from perception.labels import OBSTACLE_TRAIN
from perception.render import render_bev, write_png
from planning.demo import make_demo, nearest_label_fill
from planning.evaluate import draw_paths, markdown_table, summarize
from planning.simulate import Outcome, TrialResult
from planning.trials import StartMode, Trial, TrialSet, load_trials
from service.cli import main


def _result(outcome: Outcome, moves: int, replans: int) -> TrialResult:
    path = tuple((0, i) for i in range(moves + 1))
    return TrialResult(outcome, moves, replans, path, discovered=((1, 1),), planned_moves=moves)


def test_summary_statistics_follow_the_method() -> None:
    results = [
        _result(Outcome.REACHED, 10, 1),
        _result(Outcome.REACHED, 20, 3),
        _result(Outcome.NO_PATH, 4, 5),
        _result(Outcome.BUDGET, 99, 7),
    ]
    s = summarize(results)
    assert (s.trials, s.reached, s.no_path, s.budget) == (4, 2, 1, 1)
    assert (s.steps.mean, s.steps.std) == (15.0, 5.0)  # population std, reached trials only
    assert (s.replans.mean, s.replans.std) == (2.0, 1.0)
    assert (s.replans_no_path.mean, s.replans_no_path.n) == (5.0, 1)
    assert s.success_rate == 0.5
    table = markdown_table({"a": s, "GT": summarize(results[:1])}, "T")
    lines = table.splitlines()
    assert lines[0] == "### T"
    assert "| | a | GT |" in lines
    assert "| path steps (moves) | 15.0 (5.0) | 10.0 (0.0) |" in lines
    assert "| replans (no path found) | 5.0 (0.0) | - |" in lines
    assert "| success | 2/4 (50%) | 1/1 (100%) |" in lines
    assert "a 1" in table  # the budget footnote names the map


def test_draw_paths_marks_discoveries_and_paths() -> None:
    belief = np.zeros((20, 30), bool)
    belief[5, 5] = True
    path = tuple((10, c) for c in range(2, 13))
    res = TrialResult(Outcome.REACHED, 10, 0, path, discovered=((15, 20),))
    trials = TrialSet(StartMode.FIXED, 0, (20, 30), (Trial((10, 2), (10, 12)),))
    img = draw_paths(belief, [res], trials, min_size=300)
    k = 10  # 300 / 30
    assert img.shape == (200, 300, 3)
    assert tuple(img[5 * k + k // 2, 5 * k + 1]) == (40, 40, 40)  # belief obstacle
    assert tuple(img[15 * k + 1, 20 * k + 1]) == (200, 0, 200)  # discovered: magenta
    assert tuple(img[18 * k, 28 * k]) == (250, 244, 222)  # free: cream, as in the service panel
    mid = img[10 * k + k // 2, int(7.5 * k)]
    assert mid[0] > 150 and mid[2] < 100  # the path: red


def test_demo_scene_is_deterministic_and_sensible() -> None:
    a, b = make_demo(), make_demo()
    assert np.array_equal(a.gt, b.gt) and np.array_equal(a.input, b.input)
    assert a.gt.shape == (175, 145) and a.sensor == (87, 0)
    seen = a.input > 0
    assert np.array_equal(a.input[seen], a.gt[seen])  # the sensor only reports the truth
    assert 0.05 < seen.mean() < 0.5
    assert not (a.mask & seen).any() and a.mask.any()
    filled = a.nearest[a.mask]
    assert (filled > 0).all()
    assert np.array_equal(a.nearest[~a.mask], a.input[~a.mask])
    # Hidden obstacles exist: obstacles of the GT the sensor did not see.
    assert (OBSTACLE_TRAIN[a.gt] & ~seen).sum() > 1000
    small = make_demo((64, 48))
    assert small.gt.shape == (64, 48)


def test_nearest_label_fill() -> None:
    classes = np.zeros((3, 5), np.uint8)
    classes[1, 0] = 9
    classes[1, 4] = 13
    mask = np.ones_like(classes, bool)
    mask[1, [0, 4]] = False
    out = nearest_label_fill(classes, mask)
    assert out[1, 1] == 9 and out[1, 3] == 13 and out[0, 0] == 9


def test_cli_demo_writes_everything(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    rc = main(
        [
            "eval-planning",
            "--demo",
            "--trials",
            "4",
            "--seed",
            "3",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert printed.count("| path steps (moves) |") == 2  # both start modes
    # The project's point: the shipped inpainter's map is a column when its weights exist.
    shipped = default_weights().is_file()
    names = ["input", "nearest-fill", *(["inpainted"] if shipped else []), "GT"]
    assert "| | " + " | ".join(names) + " |" in printed
    assert printed == (out / "table.md").read_text()
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["modes"]) == {"fixed", "random"}
    assert doc["source"]["inpainted"].startswith("the shipped" if shipped else "skipped")
    if shipped:
        assert (out / "demo_inpainted.png").is_file()
    for mode in doc["modes"].values():
        assert set(mode["summary"]) == set(names)
        assert mode["summary"]["GT"]["replans"]["mean"] in (0.0, None)
        assert all(len(v) == 4 for v in mode["trials"].values())
    paths = json.loads((out / "paths.json").read_text())
    assert len(paths["fixed"]["input"]) == 4
    sets = load_trials(out / "trials.json")
    assert {len(s) for s in sets.values()} == {4}
    for mode in ("fixed", "random"):
        for name in names:
            img = cv2.imread(str(out / f"paths_{mode}_{name}.png"))
            # The 700 x 580 drawing with a title strip above and a legend below.
            assert img is not None and img.shape[1] == 580 and img.shape[0] > 700 + 26
            assert (img[:26, 540:] == 255).all() and (img[:26, :200] < 128).any()  # title text


def test_cli_trials_file_is_reused(tmp_path, capsys) -> None:
    tf = tmp_path / "pairs.json"
    args = [
        "eval-planning",
        "--demo",
        "--trials",
        "3",
        "--start",
        "random",
        "--no-progress",
        "--trials-file",
        str(tf),
    ]
    assert main([*args, "--seed", "1", "--out", str(tmp_path / "a")]) == 0
    assert tf.exists()
    assert main([*args, "--seed", "2", "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    a = json.loads((tmp_path / "a" / "trials.json").read_text())
    b = json.loads((tmp_path / "b" / "trials.json").read_text())
    assert a == b and [s["mode"] for s in a["sets"]] == ["random"]


def _write_maps(tmp_path) -> tuple[str, str]:
    gt = np.full((30, 40), 9, np.uint8)
    gt[5:25, 20] = 13
    inp = gt.copy()
    inp[:, 15:] = 0
    atomic_save_npz(tmp_path / "gt.npz", target=gt)
    write_png(tmp_path / "input.png", render_bev(inp))
    return str(tmp_path / "gt.npz"), str(tmp_path / "input.png")


def test_cli_with_files(tmp_path, capsys) -> None:
    gt, inp = _write_maps(tmp_path)
    rc = main(
        [
            "eval-planning",
            "--gt",
            gt,
            "--map",
            f"scan={inp}",
            "--map",
            f"same={gt}",
            "--trials",
            "5",
            "--start",
            "fixed",
            "--sensor-range",
            "8",
            "--sense-every",
            "1",
            "--scale",
            "0.5",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "| | scan | same | GT |" in capsys.readouterr().out
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["shape"] == [15, 20] and doc["scale_factor"] == 2
    summary = doc["modes"]["fixed"]["summary"]
    assert summary["same"] == summary["GT"]  # the GT as a belief behaves exactly like GT


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--map", "nofile"], "expected NAME=FILE"),
        (["--map", "=x.png"], "expected NAME=FILE"),
        (["--map", "GT=x.png"], "reserved"),
        (["--map", "a=missing.png"], "no such file"),
        (["--map", "a=gt.npz", "--map", "a=gt.npz"], "unique"),
        (["--map", "a=small.npy"], "same shape"),
        (["--map", "a=gt.npz", "--scale", "0.3"], "scale"),
    ],
)
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys, monkeypatch, extra, needle):
    _write_maps(tmp_path)
    np.save(tmp_path / "small.npy", np.zeros((10, 10), np.uint8))
    monkeypatch.chdir(tmp_path)
    rc = main(["eval-planning", "--gt", "gt.npz", *extra, "--out", "o", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert err.startswith("imagine eval-planning: error:")


def test_cli_demo_and_files_conflict(tmp_path, capsys) -> None:
    rc = main(["eval-planning", "--demo", "--gt", "x.png", "--out", str(tmp_path)])
    assert rc == 2 and "--demo" in capsys.readouterr().err


def test_cli_plans_imagined_cells_as_costs_against_an_observation(tmp_path, capsys) -> None:
    # Truth: open road with a hedge across it that has a gate. The observation saw the left
    # part only; a "fill" grew the hedge through the gate. As walls that fill cuts every goal
    # on the right off; as a belief (the default with --observed) it cannot.
    h, w = 30, 40
    road, veg = 9, 15
    gt = np.full((h, w), road, np.uint8)
    gt[:, 25] = veg
    gt[12:16, 25] = road
    observed = gt.copy()
    observed[:, 18:] = 0
    fill = gt.copy()
    fill[:, 25] = veg
    for name, arr in (("gt", gt), ("obs", observed), ("fill", fill)):
        np.save(tmp_path / f"{name}.npy", arr)
    base = ["eval-planning", "--gt", str(tmp_path / "gt.npy"), "--map",
            f"fill={tmp_path / 'fill.npy'}", "--observed", str(tmp_path / "obs.npy"),
            "--trials", "8", "--start", "random", "--sensor-range", "6", "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "cost")]) == 0
    assert main([*base, "--imagined", "walls", "--out", str(tmp_path / "walls")]) == 0
    capsys.readouterr()
    cost = json.loads((tmp_path / "cost" / "results.json").read_text())
    walls = json.loads((tmp_path / "walls" / "results.json").read_text())
    assert cost["trust"]["maps"] == ["fill"] and walls["trust"]["maps"] == []
    sc, sw = (d["modes"]["random"]["summary"] for d in (cost, walls))
    assert sc["fill"]["reached"] == sc["GT"]["reached"]
    assert sw["fill"]["reached"] < sw["GT"]["reached"]
    # A disk robot: maps and GT inflated, still consistent.
    assert main([*base, "--robot-radius", "1", "--no-corner-cutting",
                 "--out", str(tmp_path / "fat")]) == 0
    fat = json.loads((tmp_path / "fat" / "results.json").read_text())
    assert fat["robot_radius_cells"] == 1 and fat["config"]["corner_cutting"] is False
