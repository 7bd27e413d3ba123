"""``imagine reproduce`` over several held-out test worlds (--test-sequences, --lambda-sequences)
and on the executor of perception.parallel (--jobs, --ray): scenes from every test sequence,
intervals over all of them, older results.json files still rendered, the same records and
stereo pairs whatever the backend, finished scenes read back."""

from __future__ import annotations

import copy
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from perception.parallel import Backend
from planning.results import report
from planning.results.run import ReproConfig
from planning.results.scenes import Frame, scene_quotas, select_per_sequence, select_scenes
from planning.results.stereo import StereoSource, build_stereo_pairs
from service.cli import main
from tests.planning import test_reproduce as base
from tests.planning.test_reproduce import _args, _scene_records, _write_pairs, _write_stereo

tiny = base.tiny  # the tiny pairs, weights and stereo images of test_reproduce (a fixture)

HAVE_RAY = importlib.util.find_spec("ray") is not None


def _frames(seq: str, ds: list[float]) -> list[Frame]:
    return [Frame(Path(f"{seq}/{i}.npz"), seq, f"{i:06d}", d) for i, d in enumerate(ds)]


def test_scene_quotas_share_out_evenly() -> None:
    assert scene_quotas({"10": 50, "11": 50, "12": 50}, 30) == {"10": 10, "11": 10, "12": 10}
    assert scene_quotas({"10": 50, "11": 50, "12": 50}, 31) == {"10": 11, "11": 10, "12": 10}
    # a small world gives what it has, the others take the rest
    assert scene_quotas({"10": 2, "11": 50, "12": 50}, 30) == {"10": 2, "11": 14, "12": 14}
    assert scene_quotas({"10": 2, "11": 3}, 30) == {"10": 2, "11": 3}
    with pytest.raises(ValueError, match="scenes"):
        scene_quotas({"10": 2}, 0)


def test_select_per_sequence_spans_every_world() -> None:
    one = _frames("10", [0.5, 0.1, 0.9, 0.3, 0.7, 0.2, 0.8, 0.4, 0.6])
    assert select_per_sequence(one, 5) == select_scenes(one, 5)  # one world: as before
    # 10 hard throughout, 11 an easy world: pooled quantiles take one frame of 11 only
    hard = _frames("10", list(np.linspace(0.3, 0.9, 21)))
    easy = _frames("11", [0.05, 0.06, 0.08, 0.1])
    assert [f.sequence for f in select_scenes(hard + easy, 6)].count("11") == 1
    picked = select_per_sequence(hard + easy, 6)
    assert [f.sequence for f in picked].count("11") == 3
    assert [f.difficulty for f in picked if f.sequence == "10"] == pytest.approx([0.3, 0.6, 0.9])
    assert [f.difficulty for f in picked] == sorted(f.difficulty for f in picked)


def test_format_sequences() -> None:
    assert report.format_sequences([f"{i:02d}" for i in range(10)]) == "00-09"
    assert report.format_sequences(["10", "12", "13", "14", "03"]) == "03, 10, 12-14"


def test_config_refuses_overlapping_sequences(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="share 03"):
        ReproConfig(data=tmp_path, out=tmp_path, test_sequences=("03",))
    with pytest.raises(ValueError, match="two-digit"):
        ReproConfig(data=tmp_path, out=tmp_path, test_sequences=())


@pytest.fixture(scope="module")
def worlds(tiny: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The tiny pairs plus a second test world 11 (3 pairs) and a lambda world 01."""
    data, weights = tiny
    root = tmp_path_factory.mktemp("worlds")
    shutil.copytree(data, root / "pairs")
    _write_pairs(root / "pairs", "11", 3)
    _write_pairs(root / "pairs", "01", 2)
    return root / "pairs", weights


def test_several_test_worlds_end_to_end(
    worlds: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, weights = worlds
    out = tmp_path / "out"
    argv = _args(data, weights, out, "--no-docs", "--test-sequences", "10-11",
                 "--lambda-sequences", "00,01", "--scenes", "5")  # fmt: skip
    assert main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    t = doc["test"]
    assert t["sequences"] == ["10", "11"] and t["sequence"] == "10,11"
    assert t["pairs"] == 7 and t["pairs_per_sequence"] == {"10": 4, "11": 3}
    assert t["scenes_per_sequence"] == {"10": 3, "11": 2}
    assert t["lambda_sequences"] == ["00", "01"] and t["train_pairs"] == 4
    lid = doc["planning"]["lidar"]
    assert {s["sequence"] for s in lid["scenes"]} == {"10", "11"}
    # the intervals run over the scenes of both worlds; each world has its own block too
    assert lid["overall"]["fixed"]["scenes"] == 5
    assert {q: a["fixed"]["scenes"] for q, a in lid["sequences"].items()} == {"10": 3, "11": 2}
    assert doc["backend"] == "serial"
    text = (out / "reproduction.md").read_text()
    assert "Test sequences 10, 11 (2 held-out worlds): 7 pairs (10: 4, 11: 3)" in text
    assert "shared out evenly between the 2 test sequences (10: 3, 11: 2)" in text
    assert "| sequence | start | scenes |" in text and "sequences 00-01" in text
    assert "sequence 10:" not in text.lower()

    # An older results.json (one test sequence, no backend, no per-world blocks) still renders.
    old = copy.deepcopy(doc)
    old["test"] = {k: v for k, v in t.items() if k in ("pairs", "train_pairs", "planning_gt")}
    old["test"]["sequence"] = "10"
    old.pop("backend")
    old["settings"]["jobs"] = 1
    old["quick"] = False
    for study in old["planning"].values():
        study.pop("sequences", None)
    old_text = report.section_markdown(old)
    assert "Test sequence 10: 7 pairs (4 training pairs in 00-09" in old_text
    assert "1 worker processes" in old_text and "| sequence |" not in old_text

    # Overlapping or missing test worlds: one line, exit 2.
    assert main(_args(data, weights, tmp_path / "o", "--test-sequences", "00")) == 2
    assert "share 00" in capsys.readouterr().err
    assert main(_args(data, weights, tmp_path / "o", "--test-sequences", "10-12")) == 2
    assert "no pairs of the test sequence 12" in capsys.readouterr().err


def test_lambda_scenes_are_read_back(
    tiny: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An interrupted lambda search keeps its finished scenes: a rerun reads them back."""
    import planning.results.run as run_mod

    data, weights = tiny
    out = tmp_path / "out"
    assert main(_args(data, weights, out, "--no-docs")) == 0
    chosen = json.loads((out / "results.json").read_text())["lambda"]
    assert len(list((out / "lambda_scenes").glob("*.json"))) == len(chosen["scenes"]) == 2
    (out / "lambda_search.json").unlink()  # as if stopped before the search was summed up

    def boom(job: object) -> dict:
        raise AssertionError("a finished lambda scene was run again")

    monkeypatch.setattr(run_mod, "run_lambda_scene", boom)
    assert main(_args(data, weights, out, "--no-docs")) == 0
    assert json.loads((out / "results.json").read_text())["lambda"] == chosen


def _backend_args(backend: str) -> list[str]:
    return {"processes": ["--jobs", "2"], "ray": ["--ray", "--jobs", "2"]}[backend]


@pytest.mark.parametrize("backend", ["processes", "ray"])
def test_scenes_do_not_depend_on_the_backend(
    worlds: tuple[Path, Path], tmp_path: Path, backend: str
) -> None:
    if backend == "ray" and not HAVE_RAY:
        pytest.skip("ray is not installed (the [ray] extra)")
    data, weights = worlds
    common = ["--no-docs", "--test-sequences", "10-11", "--lambda-sequences", "00,01",
              "--scenes", "4"]  # fmt: skip
    serial = tmp_path / "serial"
    assert main(_args(data, weights, serial, *common)) == 0
    other = tmp_path / backend
    shutil.copytree(serial / "cache", other / "cache")  # the network outputs: no inference
    assert main(_args(data, weights, other, *common, *_backend_args(backend))) == 0
    a = json.loads((serial / "results.json").read_text())
    b = json.loads((other / "results.json").read_text())
    assert b["planning"]["lidar"]["scenes_computed"] == 4
    assert _scene_records(other) == _scene_records(serial)
    assert b["lambda"] == a["lambda"]
    assert b["planning"]["lidar"]["overall"] == a["planning"]["lidar"]["overall"]
    assert b["backend"] == ("2 processes" if backend == "processes" else "local Ray, 2 workers")


def _npz_arrays(root: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for p in sorted(root.rglob("*.npz")):
        with np.load(p) as z:
            out[str(p.relative_to(root))] = {k: z[k] for k in z.files}
    return out


def test_stereo_pairs_do_not_depend_on_the_backend(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    """One shard per sequence; serial and a 2-process pool write the same files, a rerun keeps
    them, the frames come back in the order given."""
    data, _ = tiny
    sk = tmp_path / "sk"
    shutil.copytree(data.parent / "sk", sk)
    pairs = tmp_path / "pairs"
    shutil.copytree(data / "10", pairs / "10")
    _write_pairs(pairs, "11", 2)
    _write_stereo(sk, "11", ["000000"])  # 000005 of 11 has no images: skipped
    src = StereoSource(sk, labels="oracle")
    frames = [Frame(p, p.parent.name, p.stem, 0.0) for p in sorted(pairs.rglob("*.npz"))]
    frames = frames[::-1]  # any order: the result follows it
    a, skipped_a = build_stereo_pairs(src, frames, tmp_path / "a", False)
    b, skipped_b = build_stereo_pairs(src, frames, tmp_path / "b", False,
                                      backend=Backend("processes", 2))  # fmt: skip
    assert [f.key for f in a] == [f.key for f in b] == [
        f.key for f in frames if f.key != "11_000005"
    ]
    assert skipped_a == skipped_b and len(skipped_a) == 1 and "11_000005" in skipped_a[0]
    assert [f.difficulty for f in a] == [f.difficulty for f in b]
    arrays_a, arrays_b = _npz_arrays(tmp_path / "a"), _npz_arrays(tmp_path / "b")
    assert arrays_a.keys() == arrays_b.keys() and len(arrays_a) == 5
    for k in arrays_a:
        for name, arr in arrays_a[k].items():
            np.testing.assert_array_equal(arr, arrays_b[k][name])
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "b").rglob("*.npz")}
    build_stereo_pairs(src, frames, tmp_path / "b", False, backend=Backend("processes", 2))
    assert stamp == {p: p.stat().st_mtime_ns for p in (tmp_path / "b").rglob("*.npz")}
