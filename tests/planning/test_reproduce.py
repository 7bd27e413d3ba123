from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from perception.atomic import atomic_save_npz
from perception.grid import GridSpec
from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.model import InpaintNet
from perception.io import Calib, write_calib, write_image
from planning.demo import make_demo
from planning.evaluate import summarize
from planning.probabilistic import DEFAULT_LAMBDAS
from planning.results.report import replace_section, update_section
from planning.results.scenes import Frame, assign_buckets, difficulty, select_scenes, showcase
from planning.results.stats import (
    Targets,
    aggregate,
    check_targets,
    combine_modes,
    scene_means,
)
from planning.results.stereo import StereoSource, build_stereo_pairs, stereo_unavailable
from planning.results.study import COLUMNS, SceneJob, SceneMaps, records_to_results, run_scene
from planning.simulate import SimConfig
from service.cli import main

# ---------------------------------------------------------------- scenes


def test_difficulty_is_the_unknown_share_of_the_hull() -> None:
    classes = np.zeros((4, 4), np.uint8)
    classes[0, :3] = 9  # 3 observed
    mask = np.zeros((4, 4), bool)
    mask[1:3, :3] = True  # 6 unknown in the hull
    mask[0, 0] = True  # observed: not unknown
    assert difficulty(classes, mask) == pytest.approx(6 / 9)
    assert difficulty(np.zeros((2, 2), np.uint8), np.zeros((2, 2), bool)) == 0.0


def _frames(ds: list[float]) -> list[Frame]:
    return [Frame(Path(f"{i}.npz"), "10", f"{i:06d}", d) for i, d in enumerate(ds)]


def test_scene_selection_spans_the_difficulty_range() -> None:
    frames = _frames([0.5, 0.1, 0.9, 0.3, 0.7, 0.2, 0.8, 0.4, 0.6])
    picked = select_scenes(frames, 5)
    assert [f.difficulty for f in picked] == [0.1, 0.3, 0.5, 0.7, 0.9]
    assert len(select_scenes(frames, 50)) == 9  # capped at the frames there are
    buckets = assign_buckets(picked)
    assert [buckets[f.key] for f in picked] == ["easy", "easy", "medium", "medium", "hard"]
    shows = showcase(picked)
    assert {b: f.difficulty for b, f in shows.items()} == {
        "easy": 0.3, "medium": 0.7, "hard": 0.9
    }
    with pytest.raises(ValueError):
        select_scenes(frames, 0)


# ---------------------------------------------------------------- stats


def _rec(outcomes: str, moves: list[int], replans: list[int]) -> dict:
    names = {"r": "reached", "n": "no_path", "b": "budget"}
    return {"outcome": [names[o] for o in outcomes], "moves": moves, "replans": replans}


COLS = ["input", "ours", "GT"]


def test_scene_means_use_only_trials_reached_on_every_column() -> None:
    rec = {
        "input": _rec("rrr", [30, 40, 99], [3, 5, 9]),
        "ours": _rec("rrn", [20, 30, 5], [1, 2, 7]),
        "GT": _rec("rrr", [10, 20, 50], [0, 0, 0]),
    }
    steps, replans, n = scene_means(rec, COLS)
    assert n == 2
    assert steps.tolist() == [35.0, 25.0, 15.0] and replans.tolist() == [4.0, 1.5, 0.0]
    none = {c: _rec("n", [1], [1]) for c in COLS}
    s, _, n0 = scene_means(none, COLS)
    assert n0 == 0 and np.isnan(s).all()


def test_aggregate_cuts_gap_and_intervals() -> None:
    scenes = [
        {"input": _rec("rr", [40, 40], [4, 4]), "ours": _rec("rr", [30, 30], [2, 2]),
         "GT": _rec("rr", [20, 20], [0, 0])},
        {"input": _rec("rn", [60, 1], [6, 3]), "ours": _rec("rr", [40, 9], [2, 0]),
         "GT": _rec("rr", [40, 9], [0, 0])},
        {c: _rec("n", [1], [2]) for c in COLS},  # no paired trial: out of steps/replans
    ]
    a = aggregate(scenes, COLS, "input", "GT", boot=300, seed=1)
    assert (a["scenes"], a["paired_scenes"], a["paired_trials"]) == (3, 2, 3)
    col = a["columns"]
    assert col["input"]["steps"]["mean"] == 50.0 and col["ours"]["steps"]["mean"] == 35.0
    assert col["GT"]["steps"]["mean"] == 30.0
    assert col["input"]["replans"]["mean"] == 5.0 and col["ours"]["replans"]["mean"] == 2.0
    assert col["input"]["success"]["mean"] == pytest.approx(3 / 5)
    assert col["input"]["replans_no_path"]["mean"] == pytest.approx(5 / 2)  # (3 + 2) / 2
    cut = a["vs_baseline"]["ours"]
    assert cut["steps_cut"]["mean"] == pytest.approx(0.3)
    assert cut["replans_cut"]["mean"] == pytest.approx(0.6)
    assert a["gap_closed"]["ours"]["mean"] == pytest.approx(15 / 20)
    for ci in (col["ours"]["steps"], cut["steps_cut"], a["gap_closed"]["ours"]):
        assert ci["lo"] <= ci["mean"] <= ci["hi"]
    assert col["input"]["steps"]["lo"] == 40.0 and col["input"]["steps"]["hi"] == 60.0
    # Same seed, same intervals.
    assert aggregate(scenes, COLS, "input", "GT", boot=300, seed=1) == a

    modes = combine_modes([scenes[0], scenes[1]])
    assert modes["input"]["moves"] == [40, 40, 60, 1]

    buckets = {"easy": {"fixed": a}, "hard": {"fixed": aggregate(scenes[1:2], COLS, "input",
                                                                 "GT", boot=50)}}
    old = Targets(steps_cut=0.25, replans_cut=0.40, gap_closed=0.60, beat=None)
    rows = check_targets({"fixed": a}, buckets, "ours", "input", old)
    met = {r["target"].split(" >=")[0]: r["met"] for r in rows}
    assert met["path steps cut"] is True  # 30% >= 25%
    assert met["replans cut"] is True  # 60% >= 40%
    assert met["baseline-to-GT gap closed"] is True  # 75% >= 60%
    assert rows[-1]["met"] is True
    worse = {"input": _rec("r", [40], [1]), "ours": _rec("r", [50], [5]),
             "GT": _rec("r", [30], [0])}
    bad = aggregate([worse], COLS, "input", "GT", boot=50)
    assert bad["gap_closed"]["ours"]["mean"] == pytest.approx(-1.0)
    rows = check_targets({"fixed": bad}, {"hard": {"fixed": bad}}, "ours", "input", old)
    assert [r["met"] for r in rows] == [False, False, False, True, False]
    assert "hard steps" in rows[-1]["values"]["fixed"]
    # No gap to close (the baseline drive is as short as the GT's): undefined, not "met".
    flat = {c: _rec("r", [40], [0]) for c in COLS}
    agg = aggregate([flat], COLS, "input", "GT", boot=50)
    assert agg["gap_closed"]["ours"]["mean"] is None
    assert agg["vs_baseline"]["ours"]["replans_cut"]["mean"] is None  # 0 baseline replans
    assert [r["met"] for r in check_targets({"fixed": agg}, {}, "ours", "input", old)][1:3] == [
        None, None]


def test_success_target_and_gap_ahead_of_a_column() -> None:
    cols = ("input", "ours", "nearest", "GT")
    # Ours loses one goal of ten that the baseline reaches: 10 points short.
    scenes = [{
        "input": _rec("r" * 10, [50] * 10, [4] * 10),
        "ours": _rec("r" * 9 + "n", [30] * 9 + [3], [1] * 10),
        "nearest": _rec("r" * 10, [40] * 10, [2] * 10),
        "GT": _rec("r" * 10, [20] * 10, [0] * 10),
    } for _ in range(3)]
    a = aggregate(scenes, cols, "input", "GT", boot=200, seed=0, ours="ours")
    assert a["vs_ours"]["input"]["success_diff"]["mean"] == pytest.approx(-0.1)
    # gap: ours (50 - 30) / 30, nearest (50 - 40) / 30 -> difference 1/3 on every resample
    assert a["vs_ours"]["nearest"]["gap_closed_diff"]["mean"] == pytest.approx(1 / 3)
    assert a["vs_ours"]["nearest"]["gap_closed_diff"]["lo"] == pytest.approx(1 / 3)
    rows = check_targets({"fixed": a}, {"easy": {"fixed": a}}, "ours", "input", Targets())
    by = {r["target"].split(" (")[0].split(" >=")[0]: r for r in rows}
    assert by["baseline-to-GT gap closed"]["met"] is False  # 67% < 75%
    assert by["gap closed ahead of nearest"]["met"] is True
    succ = next(r for r in rows if r["target"].startswith("success"))
    assert succ["met"] is False and "overall -10.0 pt" in succ["values"]["fixed"]
    world = check_targets({"fixed": a}, {}, "ours", "input", Targets.for_truth("world"))
    assert [r["target"].split(" >=")[0] for r in world][:2] == ["path steps cut", "replans cut"]


# ---------------------------------------------------------------- docs section


def test_replace_section_touches_only_its_own_section(tmp_path: Path) -> None:
    text = "# Results\n\n## Other\n\nkeep\n\n## Reproduction\n\nold\n### sub\nold too\n\n## Later\nz\n"
    new = replace_section(text, "## Reproduction", "## Reproduction\n\nnew\n")
    assert new == "# Results\n\n## Other\n\nkeep\n\n## Reproduction\n\nnew\n\n## Later\nz\n"
    appended = replace_section("# Results\n\n## Other\nx\n", "## Reproduction", "## Reproduction\ny")
    assert appended == "# Results\n\n## Other\nx\n\n## Reproduction\ny\n"
    last = replace_section("## Reproduction\nold\n", "## Reproduction", "## Reproduction\nnew\n")
    assert last == "## Reproduction\nnew\n"
    path = tmp_path / "d" / "RESULTS.md"
    update_section(path, "## Reproduction", "## Reproduction\n\nfirst\n")
    update_section(path, "## Reproduction", "## Reproduction\n\nsecond\n")
    assert path.read_text() == "# Results\n\n## Reproduction\n\nsecond\n"


# ---------------------------------------------------------------- end to end


GRID = GridSpec(0.0, 12.8, -6.4, 6.4, 0.2)  # 64 x 64 cells
WALL_DISPARITY = 47  # px: a wall 700 * 0.54 / 47 = 8.04 m ahead


def _write_stereo(root: Path, seq: str, frames: list[str], garble: int = 0) -> None:
    """A rectified pair of a textured wall facing the camera (constant disparity), labelled
    building in ``semantic_2``, and a KITTI-like calibration (f = 700 px, baseline 0.54 m).
    ``garble`` > 0 replaces that many columns of the right image by unrelated texture, so the
    left pixels that match there get inconsistent disparities."""
    rng = np.random.default_rng(0)
    h, w, d = 96, 320, WALL_DISPARITY
    left = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    right = np.zeros_like(left)
    right[:, : w - d] = left[:, d:]  # left pixel x appears at x - d on the right
    if garble:
        right[:, 120 : 120 + garble] = rng.integers(0, 256, (h, garble, 3))
    p2 = np.array([[700.0, 0, 160, 0], [0, 700, 48, 0], [0, 0, 1, 0]])
    p3 = p2.copy()
    p3[0, 3] = -700 * 0.54
    tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])  # velodyne -> camera axes
    folder = root / "sequences" / seq
    write_calib(folder / "calib.txt", Calib(p2, p3, p2, p3, tr))
    for f in frames:
        write_image(folder / "image_2" / f"{f}.png", left)
        write_image(folder / "image_3" / f"{f}.png", right)
        (folder / "semantic_2").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / "semantic_2" / f"{f}.png"), np.full((h, w), 50, np.uint16))


def _write_pairs(root: Path, seq: str, n: int) -> None:
    """Tiny pairs from the demo street at 64 x 64, its camera wedge varied per frame (so the
    difficulty varies) and every other frame mirrored."""
    for i in range(n):
        scene = make_demo((64, 64), fov_deg=50.0 + 15.0 * i)
        arrays = [scene.input, scene.mask, scene.gt]
        if i % 2:
            arrays = [a[::-1].copy() for a in arrays]
        inp, mask, gt = arrays
        voxel = np.where(mask | (inp > 0), gt, 0).astype(np.uint8)
        meta = {"sequence": seq, "frame": 5 * i, "grid": GRID.to_dict()}
        atomic_save_npz(root / seq / f"{5 * i:06d}.npz", input=inp, mask=mask, target=voxel,
                        target_world=gt, meta=np.array(json.dumps(meta)))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("repro")
    data = root / "pairs"
    _write_pairs(data, "00", 2)
    _write_pairs(data, "10", 4)
    torch.manual_seed(0)
    cfg = InpaintConfig(width=4)
    weights = root / "w.pt"
    save_export(weights, InpaintNet(cfg), cfg, {"pool_factor": 2})
    _write_stereo(root / "sk", "10", [f"{5 * i:06d}" for i in range(4)])
    return data, weights


def _args(data: Path, weights: Path, out: Path, *extra: str) -> list[str]:
    return ["reproduce", "--data", str(data), "--weights", str(weights), "--out", str(out),
            "--quick", "--sensor-range", "10", "--sigma", "4", "--no-progress", *extra]


def _scene_records(out: Path) -> dict:
    return {p.name: json.loads(p.read_text())["records"]
            for p in sorted((out / "scenes" / "lidar").glob("*.json"))}


def test_quick_reproduce_end_to_end(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    data, weights = tiny
    docs = tmp_path / "docs" / "RESULTS.md"
    docs.parent.mkdir()
    docs.write_text("# Results\n\n## Other\n\nkeep me\n\n## Reproduction\n\nstale\n\n"
                    "## Later\n\nalso keep\n")
    out = tmp_path / "out"
    sk = data.parent / "sk"
    stereo = ["--sk-root", str(sk), "--stereo", "--stereo-labels", "oracle"]
    assert main(_args(data, weights, out, "--docs", str(docs), *stereo)) == 0

    doc = json.loads((out / "results.json").read_text())
    assert doc["format"] == "imagine-reproduce/1" and doc["quick"] is True
    lid = doc["planning"]["lidar"]
    assert len(lid["scenes"]) == 3 and lid["scenes_computed"] == 3
    assert [s["bucket"] for s in lid["scenes"]] == ["easy", "medium", "hard"]
    diffs = [s["difficulty"] for s in lid["scenes"]]
    assert diffs == sorted(diffs)
    assert all(s["gt_source"] == "target" for s in lid["scenes"])  # the method's protocol
    assert doc["lambda"]["chosen"] in {f"linear:{x:g}" for x in DEFAULT_LAMBDAS}
    assert doc["lambda"]["source"].startswith("search")
    assert doc["stereo"]["available"] is True and doc["stereo"]["pairs"] == 4
    assert len(doc["planning"]["stereo"]["scenes"]) == 3
    assert set(doc["inpainting"]["stereo"]) == {"voxel", "world"}
    assert doc["figures"]["fig4_stereo"] is True
    scores = doc["inpainting"]["lidar"]
    assert set(scores) == {"voxel", "world"}
    assert set(scores["voxel"]["methods"]) == {"ours", "nearest", "majority", "free"}
    assert scores["voxel"]["pairs"] == 4

    # Per-scene records: 5 trials per mode and column; the GT belief never replans; the
    # summaries in results.json are the method's statistics of those records.
    records = _scene_records(out)
    assert len(records) == 3
    for name, rec in records.items():
        key = name[:-5]
        for mode in ("fixed", "random"):
            assert set(rec[mode]) == set(COLUMNS)
            assert all(len(rec[mode][c]["moves"]) == 5 for c in COLUMNS)
            assert not any(rec[mode]["GT"]["replans"])
            for c in COLUMNS:
                s = summarize(records_to_results(rec[mode][c])).to_dict()
                assert lid["per_scene"][key][mode][c] == s
    agg = lid["overall"]["fixed"]
    assert agg["scenes"] == 3 and agg["columns"]["GT"]["replans"]["mean"] in (0.0, None)
    assert len(lid["targets"]) == 4
    # Paired on the baseline, ours and GT alone: the same records, fewer columns to agree, so
    # at least as many trials; GT's own cut is the same statistic of the same kind of means.
    for mode in ("fixed", "random", "both"):
        mine, every = lid["ours_only"][mode], lid["overall"][mode]
        assert set(mine["columns"]) == {"input", "inpainted", "GT"}
        assert mine["paired_trials"] >= every["paired_trials"]
        want = sum(
            int(np.all([np.asarray(rec[m][c]["outcome"]) == "reached"
                        for c in ("input", "inpainted", "GT")], axis=0).sum())
            for rec in records.values()
            for m in (("fixed", "random") if mode == "both" else (mode,)))
        assert mine["paired_trials"] == want

    text = docs.read_text()
    assert "keep me" in text and "also keep" in text and "stale" not in text
    assert text.count("## Reproduction") == 1
    assert "### Targets" in text and "Quick run" in text
    assert "### Planning with stereo input" in text and "### Inpainting (stereo input)" in text
    assert text.count("Paired on `input`, `inpainted` and `GT` only") == 2  # lidar and stereo
    assert (out / "reproduction.md").read_text() in text
    for fig in ("reproduction_fig4.png", "reproduction_fig5.png"):
        assert (docs.parent / "img" / fig).stat().st_size > 0
        assert f"img/{fig}" in text

    # A rerun with the same settings reads every scene and network output from the cache.
    first = (out / "reproduction.md").read_text()
    assert main(_args(data, weights, out, "--no-docs", *stereo)) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["planning"]["lidar"]["scenes_computed"] == 0
    assert again["inference_computed"] == 0
    assert again["planning"]["lidar"]["overall"] == lid["overall"]
    assert _scene_records(out) == records

    def numbers(text: str) -> str:  # the report from the aggregates to the timings
        return text.split("### Planning: aggregate")[1].split("### Timing")[0]

    assert numbers((out / "reproduction.md").read_text()) == numbers(first)

    # Two worker processes give exactly the same trials and outcomes (the network outputs and
    # the lambda search are copied over, so only the scenes are simulated again).
    out2 = tmp_path / "out2"
    shutil.copytree(out / "cache", out2 / "cache")
    for name in ("lambda_search.json", "inpainting_lidar.json"):
        shutil.copy(out / name, out2 / name)
    assert main(_args(data, weights, out2, "--no-docs", "--jobs", "2")) == 0
    assert json.loads((out2 / "results.json").read_text())["planning"]["lidar"][
        "scenes_computed"] == 3
    assert _scene_records(out2) == records


def test_shared_trials_are_the_same_for_every_network(tiny: tuple[Path, Path],
                                                      tmp_path: Path) -> None:
    """--trials-on shared draws a scene's trials where the baseline and the truth are free, so
    two networks plan the same trials (paired runs); the default draws them where every
    column's map is free, the network's argmax included."""
    data, weights = tiny
    torch.manual_seed(7)
    cfg = InpaintConfig(width=4)
    other = tmp_path / "other.pt"
    save_export(other, InpaintNet(cfg), cfg, {"pool_factor": 2})

    def trials(w: Path, out: Path, *extra: str) -> dict:
        assert main(_args(data, w, out, "--no-docs", *extra)) == 0
        return {p.name: json.loads(p.read_text())["trials"]
                for p in sorted((out / "scenes" / "lidar").glob("*.json"))}

    a = trials(weights, tmp_path / "a", "--trials-on", "shared")
    b = trials(other, tmp_path / "b", "--trials-on", "shared")
    assert a and a == b
    doc = json.loads((tmp_path / "a" / "results.json").read_text())
    assert doc["settings"]["trials_on"] == "shared"
    assert "--trials-on shared" in (tmp_path / "a" / "reproduction.md").read_text()
    # The cache knows the rule: the default rule recomputes rather than reading these back.
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    assert main(_args(data, weights, tmp_path / "c", "--no-docs")) == 0
    assert json.loads((tmp_path / "c" / "results.json").read_text())["planning"]["lidar"][
        "scenes_computed"] == 3


def test_shared_trials_count_a_walled_in_goal_as_that_columns_failure() -> None:
    """With shared trials a goal may lie inside a walls column's imagined obstacle: that column
    finds no path (it does not raise), the trust-aware column still plans there."""
    free = np.zeros((24, 24), bool)
    walls = free.copy()
    walls[:, 12:] = True  # the argmax imagines the right half blocked
    maps = SceneMaps(beliefs={"input": free, "inpainted": free, "argmax": walls,
                              "nearest": free, "GT": free},
                     costs={"inpainted": np.where(walls, 3.0, 1.0)})
    job = SceneJob("t", maps, 20, 5, 4.0, SimConfig(sensor_range=8.0), "shared")
    doc = run_scene(job)
    goals = [g for _, g in doc["trials"]["random"]["trials"]]
    inside = [g[1] >= 12 for g in goals]
    assert any(inside) and not all(inside)
    argmax = doc["records"]["random"]["argmax"]["outcome"]
    ours = doc["records"]["random"]["inpainted"]["outcome"]
    assert [o == "no_path" for o in argmax] == inside
    assert all(o == "reached" for o in ours)
    with pytest.raises(ValueError, match="all' or 'shared"):
        run_scene(SceneJob("t", maps, 2, 5, 4.0, SimConfig(), "some"))


def test_reproduce_reports_bad_input(tiny: tuple[Path, Path], tmp_path: Path,
                                     capsys: pytest.CaptureFixture) -> None:
    data, weights = tiny
    rc = main(_args(data, tmp_path / "missing.pt", tmp_path / "o", "--no-docs"))
    assert rc == 2 and "missing.pt" in capsys.readouterr().err
    empty = tmp_path / "empty"
    (empty / "00").mkdir(parents=True)
    rc = main(_args(empty, weights, tmp_path / "o", "--no-docs"))
    assert rc == 2 and "test sequence 10" in capsys.readouterr().err
    rc = main(_args(data, weights, tmp_path / "o", "--no-docs", "--lambdas", "-1"))
    assert rc == 2 and "lambda" in capsys.readouterr().err


def test_stereo_pairs_place_the_wall_at_its_depth(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    data, _ = tiny
    sk = data.parent / "sk"
    src = StereoSource(sk, labels="oracle")
    assert stereo_unavailable(src) is None
    assert "no --sk-root" in stereo_unavailable(None)
    missing = StereoSource(sk, labels="segmenter", seg_weights=tmp_path / "seg.pt")
    assert "seg.pt not found" in stereo_unavailable(missing)
    frame = Frame(data / "10" / "000000.npz", "10", "000000", 0.5)
    no_images = Frame(data / "10" / "000099.npz", "10", "000099", 0.5)
    frames, skipped = build_stereo_pairs(src, [frame, no_images], tmp_path / "st", False)
    assert [f.key for f in frames] == ["10_000000"] and "10_000099" in skipped[0]
    with np.load(frames[0].path) as z:
        inp, mask = z["input"], z["mask"]
        with np.load(frame.path) as lidar:
            assert np.array_equal(z["target_world"], lidar["target_world"])
    rows, cols = np.nonzero(inp)
    assert len(rows) > 10 and set(np.unique(inp[inp > 0])) == {13}  # building
    x = (cols + 0.5) * 0.2
    assert np.all(np.abs(x - 700 * 0.54 / WALL_DISPARITY) < 0.6)  # the wall's depth
    assert rows.min() >= 20 and rows.max() <= 45  # y within the camera's view
    assert frames[0].difficulty == difficulty(inp, mask)
    stamp = frames[0].path.stat().st_mtime_ns
    again, _ = build_stereo_pairs(src, [frame], tmp_path / "st", False)
    assert again[0].path.stat().st_mtime_ns == stamp  # reused, not rebuilt
    with np.load(frames[0].path) as z:
        assert str(z["source_key"]) == "oracle:semantic_2+confidence:strict+mask:view"


def test_stereo_pairs_follow_the_mask_mode(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    """"view" (the default, the service's) imagines every unobserved cell of the camera's view,
    "hull" only those inside the observed cells' hull; same observations, and a change of
    mode rebuilds the file."""
    data, _ = tiny
    sk = data.parent / "sk"
    frame = Frame(data / "10" / "000000.npz", "10", "000000", 0.5)
    got = {}
    for mode in ("hull", "view"):
        src = StereoSource(sk, labels="oracle", mask=mode)  # type: ignore[arg-type]
        (f,), _ = build_stereo_pairs(src, [frame], tmp_path / "st", False)
        with np.load(f.path) as z:
            got[mode] = (z["input"], z["mask"], str(z["source_key"]), f.difficulty)
    assert got["hull"][2] == "oracle:semantic_2+confidence:strict"  # no suffix: the old rule
    assert got["view"][2] == "oracle:semantic_2+confidence:strict+mask:view"
    assert np.array_equal(got["hull"][0], got["view"][0])
    hull, view = got["hull"][1], got["view"][1]
    assert not (hull & ~view).any() and view.sum() > 2 * max(hull.sum(), 1)
    assert not (view & (got["view"][0] > 0)).any()
    assert got["view"][3] > got["hull"][3]  # more of the map to imagine: harder
    with pytest.raises(ValueError, match="view or hull"):
        build_stereo_pairs(StereoSource(sk, labels="oracle", mask="all"),  # type: ignore[arg-type]
                           [frame], tmp_path / "st2", False)


def test_stereo_pairs_follow_the_confidence_mode(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    """The study's stereo BEVs use the service's reliable-pixel rule: "on" keeps only the
    pixels that pass it, "off" keeps every disparity (the key of files written before the rule
    existed), and a change of mode rebuilds the file."""
    data, _ = tiny
    sk = tmp_path / "sk"
    _write_stereo(sk, "10", ["000000"], garble=20)
    frame = Frame(data / "10" / "000000.npz", "10", "000000", 0.5)
    seen = {}
    for mode in ("off", "on", "strict"):
        src = StereoSource(sk, labels="oracle", confidence=mode)  # type: ignore[arg-type]
        (f,), _ = build_stereo_pairs(src, [frame], tmp_path / "st", False)
        with np.load(f.path) as z:
            seen[mode] = (z["input"] > 0, str(z["source_key"]))
    assert seen["off"][1] == "oracle:semantic_2+mask:view"
    assert seen["on"][1] == "oracle:semantic_2+confidence:on+mask:view"
    # Oracle labels carry no probability: strict falls back to the geometric checks.
    assert np.array_equal(seen["strict"][0], seen["on"][0])
    # The garbled columns give scattered false depths that the left-right check drops.
    assert 0 < seen["on"][0].sum() < seen["off"][0].sum()
    assert not (seen["on"][0] & ~seen["off"][0]).any()
    with pytest.raises(ValueError, match="on, off or strict"):
        build_stereo_pairs(StereoSource(sk, labels="oracle", confidence="maybe"),  # type: ignore[arg-type]
                           [frame], tmp_path / "st2", False)


def test_stereo_pairs_command_and_pooled_training(
    tiny: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from perception.inpainting.data import split_pairs

    data, _ = tiny
    sk = data.parent / "sk"
    out = tmp_path / "stereo"
    rc = main(["stereo-pairs", "--pairs", str(data), "--root", str(sk), "--sequences", "10",
               "--out", str(out), "--labels", "oracle", "--quiet"])  # fmt: skip
    assert rc == 0 and "4 stereo pairs" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "10").glob("*.npz")) == [
        f"{5 * i:06d}.npz" for i in range(4)
    ]
    with np.load(out / "10" / "000000.npz") as z:  # oracle labels: geometry auto is off
        assert str(z["source_key"]) == "oracle:semantic_2+confidence:strict+mask:view"
    rc = main(["stereo-pairs", "--pairs", str(data), "--root", str(sk), "--sequences", "10",
               "--out", str(tmp_path / "hull"), "--labels", "oracle", "--quiet", "--mask",
               "hull", "--geometry", "on", "--confidence", "off"])  # fmt: skip
    assert rc == 0
    with np.load(tmp_path / "hull" / "10" / "000000.npz") as z:
        assert str(z["source_key"]) == "oracle:semantic_2+geometry:ground-unknown"
    capsys.readouterr()
    # pooled with the lidar pairs, a sequence number splits both folders alike
    train_files, val_files = split_pairs([data, out], ["10"])
    assert len(train_files) == 2 and len(val_files) == 8
    assert {p.parent.parent for p in val_files} == {data, out}
    rc = main(["stereo-pairs", "--pairs", str(data), "--root", str(sk), "--sequences", "03",
               "--out", str(out), "--labels", "oracle"])  # fmt: skip
    assert rc == 2 and "no pairs in sequences 03" in capsys.readouterr().err


def test_planning_truth_picks_voxel_or_world(tiny: tuple[Path, Path]) -> None:
    from planning.results.run import ReproConfig, _plan_gt

    data, _ = tiny
    path = data / "10" / "000005.npz"
    with np.load(path) as z:
        voxel, world = z["target"], z["target_world"]
    assert not np.array_equal(voxel, world)
    gt, src = _plan_gt(path, "voxel")
    assert src == "target" and np.array_equal(gt, voxel)
    gt, src = _plan_gt(path, "world")
    assert src == "target_world" and np.array_equal(gt, world)
    with pytest.raises(ValueError, match="planning truth"):
        ReproConfig(data=data, out=data, planning_truth="lidar")


def test_docs_are_written_only_when_named(tmp_path: Path, monkeypatch, capsys) -> None:
    import planning.results.run as run_mod

    seen: list = []

    def fake_reproduce(cfg):  # noqa: ANN001, ANN202 - records the config, computes nothing
        seen.append(cfg)
        return {"planning": {"lidar": {"targets": []}}, "timing_s": {"total": 0.0}}

    monkeypatch.setattr(run_mod, "reproduce", fake_reproduce)
    monkeypatch.chdir(tmp_path)  # where the old default docs/RESULTS.md would have been
    base = ["reproduce", "--data", "d", "--out", "o", "--weights", "w.pt"]
    assert main(base) == 0 and seen[-1].docs is None
    assert main([*base, "--no-docs"]) == 0 and seen[-1].docs is None
    assert main([*base, "--docs", "r.md"]) == 0 and seen[-1].docs == Path("r.md")
    assert "'## Reproduction' section of r.md" in capsys.readouterr().err
    assert main([*base, "--docs", "r.md", "--no-docs"]) == 2
    assert "contradict" in capsys.readouterr().err and len(seen) == 3
