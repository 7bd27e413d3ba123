import json

import numpy as np
import pytest
import torch

from perception.inpainting.baselines import nearest_fill
from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.data import find_pairs, load_pair
from perception.inpainting.fusion import NearestFusion, fuse_nearest, tune_fusion
from perception.inpainting.infer import Inpainter
from perception.inpainting.model import InpaintNet
from service.cli import main


def _uniform(h: int, w: int) -> np.ndarray:
    return np.full((19, h, w), 1 / 19, np.float32)


def test_fuse_nearest_weights_by_distance():
    classes = np.zeros((1, 12), np.uint8)
    classes[0, 0] = 9  # road at the left end
    hole = np.ones((1, 12), bool)
    hole[0, 0] = False
    probs = _uniform(1, 12)
    probs[14] = 0.5  # the network says vegetation (train id 15) everywhere
    probs /= probs.sum(0, keepdims=True)
    out = fuse_nearest(probs, classes, hole, NearestFusion(0.9, 2.0))
    assert np.allclose(out.sum(0), 1.0, atol=1e-6)
    assert out[8, 0, 1] > out[14, 0, 1]  # next to the observation: road
    assert out[14, 0, 11] > out[8, 0, 11]  # far away: the network
    w1 = 0.9 * np.exp(-1 / 2.0)
    assert out[8, 0, 1] == pytest.approx(probs[8, 0, 1] * (1 - w1) + w1, rel=1e-5)
    assert np.array_equal(out[:, 0, 0], probs[:, 0, 0])  # outside the hole: unchanged
    same = fuse_nearest(probs, classes, hole, NearestFusion(0.0, 2.0))
    assert np.allclose(same, probs)
    nothing = fuse_nearest(probs, np.zeros_like(classes), hole, NearestFusion(0.9, 2.0))
    assert np.array_equal(nothing, probs)  # no observation: nothing to copy


def test_fusion_validation_and_meta():
    with pytest.raises(ValueError, match="weight"):
        NearestFusion(1.5, 1.0)
    with pytest.raises(ValueError, match="scale_cells"):
        NearestFusion(0.5, 0.0)
    assert NearestFusion.from_meta({}) is None
    f = NearestFusion.from_meta({"fusion": {"weight": 0.7, "scale_cells": 2, "tuned_on": ["13"]}})
    assert f == NearestFusion(0.7, 2.0)


@pytest.fixture
def random_export(tmp_path):
    torch.manual_seed(0)
    cfg = InpaintConfig(width=4)
    path = tmp_path / "w.pt"
    save_export(path, InpaintNet(cfg), cfg, {"pool_factor": 1})
    return path


def test_tune_fusion_prefers_observations_over_an_untrained_network(tiny_pairs, random_export):
    files = find_pairs(tiny_pairs)
    inp = Inpainter.load(random_export)
    fusion, rows = tune_fusion(files, inp, weights=(0.5, 1.0), scales=(1.0, 100.0), progress=False)
    assert len(rows) == 5 and {(r["weight"], r["scale_cells"]) for r in rows} >= {(0.0, 1.0)}
    best = max(rows, key=lambda r: r["miou_mask"])
    assert fusion == NearestFusion(best["weight"], best["scale_cells"]) and fusion.weight > 0
    none_row = next(r for r in rows if r["weight"] == 0)
    assert best["miou_mask"] > none_row["miou_mask"]
    assert inp.fusion is None  # the search leaves the inpainter as it found it
    # weight 1 with a huge scale is the nearest-label fill itself
    inp.fusion = NearestFusion(1.0, 1e9)
    c, m, _ = load_pair(files[0], "voxel")
    assert np.array_equal(inp(c, m).classes, nearest_fill(c, m))


def test_tune_fusion_cli_writes_weights_that_apply_it(tiny_pairs, random_export, tmp_path, capsys):
    out = tmp_path / "fused.pt"
    rc = main([
        "tune-fusion", "--weights", str(random_export), "--data", str(tiny_pairs),
        "--sequences", "00", "10", "--out", str(out), "--no-progress",
    ])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| weight |" in printed and str(out) in printed
    fused = Inpainter.load(out)
    assert fused.fusion is not None
    meta = torch.load(out, weights_only=True)["meta"]
    assert meta["fusion"]["tuned_on"] == ["00", "10"] and meta["fusion"]["pairs"] == 6
    assert Inpainter.load(random_export).fusion is None  # input untouched
    ev = tmp_path / "ev"
    for flag in ([], ["--no-fusion"]):
        assert main([
            "eval-inpaint", "--data", str(tiny_pairs), "--weights", str(out), "--out", str(ev),
            "--examples", "0", "--no-progress", *flag,
        ]) == 0  # fmt: skip
        res = json.loads((ev / "results.json").read_text())
        assert (res["model"]["fusion"] == "off") == bool(flag)
    assert main([
        "tune-fusion", "--weights", str(out), "--data", str(tiny_pairs), "--sequences", "00",
        "--out", str(out),
    ]) == 2  # fmt: skip
    assert "--out must differ" in capsys.readouterr().err


def test_fused_decision_is_the_argmax_of_the_blend():
    from perception.inpainting.fusion import fused_decision
    from perception.inpainting.model import OBSTACLE_CHANNELS
    from perception.inpainting.resample import upsample

    rng = np.random.default_rng(3)
    probs_c = rng.dirichlet(np.ones(19) * 0.3, size=(20, 24)).transpose(2, 0, 1)
    classes = np.where(rng.random((40, 45)) < 0.1, rng.integers(1, 20, (40, 45)), 0)
    classes = classes.astype(np.uint8)
    hole = (classes == 0) & (rng.random((40, 45)) < 0.9)
    fusion = NearestFusion(0.8, 2.0)
    full = fuse_nearest(upsample(probs_c, 2)[:, :40, :45], classes, hole, fusion)
    filled, obst = fused_decision(probs_c, 2, classes, hole, fusion, OBSTACLE_CHANNELS.numpy())
    assert np.array_equal(filled[hole], full.argmax(0)[hole] + 1)
    assert np.allclose(obst[hole], full[OBSTACLE_CHANNELS.numpy()].sum(0)[hole], atol=1e-5)
    assert (filled[~hole] == 0).all()
