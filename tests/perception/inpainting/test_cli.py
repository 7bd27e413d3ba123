import json
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.inpainting.baselines import BASELINES
from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.data import find_pairs
from perception.inpainting.evaluate import evaluate_pairs
from perception.inpainting.model import InpaintNet
from perception.render import read_bev_png, render_bev, write_png
from service.cli import main

from .conftest import make_pair


@pytest.fixture
def export(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    cfg = InpaintConfig(width=4)
    path = tmp_path / "w.pt"
    save_export(path, InpaintNet(cfg), cfg, {"pool_factor": 2})
    return path


def test_eval_inpaint_cli(tiny_pairs, export, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main([
        "eval-inpaint", "--data", str(tiny_pairs), "--weights", str(export), "--out", str(out),
        "--examples", "2", "--no-progress",
    ])  # fmt: skip
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["pairs"] == 2 and res["sequences"] == ["10"]
    assert set(res["methods"]) == {"ours", "nearest", "majority", "free"}
    for r in res["methods"].values():
        assert 0 <= r["miou_mask"] <= 1 and 0 <= r["obstacle_mask"]["accuracy"] <= 1
    assert "| nearest |" in (out / "results.md").read_text()
    grid = read_bev_png(out / "examples.png")[0]
    assert grid.shape[0] > 2 * 32 and grid.shape[1] >= 4 * 32
    assert "mIoU mask" in capsys.readouterr().out


def test_eval_scores_perfect_fill_and_free_fill(tiny_pairs):
    files = find_pairs(tiny_pairs, ["10"])

    def oracle(c, m):  # the world truth itself
        with np.load(files[oracle.i]) as z:
            oracle.i += 1
            world = z["target_world"]
        hole = m & (c == 0)
        return np.where(hole, world, c)

    oracle.i = 0
    res, rows = evaluate_pairs(
        files, {"oracle": oracle, "free": BASELINES["free"]}, "world", 0, progress=False
    )
    assert res["methods"]["oracle"]["miou_mask"] == 1.0
    assert res["methods"]["oracle"]["obstacle_mask"]["accuracy"] == 1.0
    free = res["methods"]["free"]
    assert free["class_iou_mask"]["building"] == 0.0 and 0 < free["class_iou_mask"]["road"] < 1
    assert rows == []


def test_eval_errors(tiny_pairs, export, capsys):
    assert main(["eval-inpaint", "--data", str(tiny_pairs), "--sequences", "07",
                 "--weights", str(export)]) == 2  # fmt: skip
    assert "no pairs" in capsys.readouterr().err
    assert main(["eval-inpaint", "--data", str(tiny_pairs), "--weights", "/nope.pt"]) == 2
    assert "/nope.pt" in capsys.readouterr().err


def test_inpaint_png_cli(export, tmp_path, capsys):
    pair = make_pair(32, np.random.default_rng(4))
    src = tmp_path / "in.png"
    write_png(src, render_bev(pair["input"], pair["mask"]))
    out, prob = tmp_path / "out.png", tmp_path / "prob.png"
    rc = main(["inpaint", "--input", str(src), "--out", str(out), "--weights", str(export),
               "--prob", str(prob), "--precision", "bf16"])  # fmt: skip
    assert rc == 0
    classes, mask = read_bev_png(out)
    known = pair["input"] > 0
    hole = pair["mask"] & ~known
    assert np.array_equal(classes[known], pair["input"][known])
    assert (classes[hole] > 0).all() and (classes[~known & ~hole] == 0).all()
    assert not mask.any()
    assert prob.is_file()
    assert json.loads(capsys.readouterr().out)["cells_filled"] == int(hole.sum())
    assert main(["inpaint", "--input", str(tmp_path / "x.png"), "--out", str(out)]) == 2


def test_train_cli(tiny_pairs, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--data", str(tiny_pairs), "--out", str(run), "--size", "32", "--batch", "2",
            "--width", "4", "--epochs", "1", "--no-progress", "--val-sequences", "10"]  # fmt: skip
    assert main(args + ["--max-steps", "1"]) == 0
    assert (run / "checkpoint.pt").is_file()
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--resume", "--bf16"]) == 0
    assert (run / "inpaint.pt").is_file() and (run / "log.csv").is_file()
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r"),
                 "--val-sequences", "13"]) == 2


def test_train_has_no_default_validation_sequence(tiny_pairs, tmp_path, capsys):
    # A default of 10 (the test sequence) picked the best epoch on the test score.
    with pytest.raises(SystemExit) as exc:
        main(["train", "--data", str(tiny_pairs), "--out", str(tmp_path / "run")])
    assert exc.value.code == 2 and "--val-sequences" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(required, no default" in text and "not 10, the test sequence" in text
