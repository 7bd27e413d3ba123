"""``imagine train-seg`` (smoke, resume, export) and the ``Segmenter`` wrapper."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
import torch

from perception.labels import CITYSCAPES_TO_TRAIN
from perception.segmentation.deeplab import build_deeplabv3plus, load_deeplabv3plus
from perception.segmentation.segmenter import Segmenter, detect_architecture
from service.cli import main


def _sequence(root, seq: str, n: int = 3, h: int = 48, w: int = 96) -> None:
    """image_2 + semantic_2 of a toy street: sky (0) on top, building (50) right, road (40)."""
    d = root / "sequences" / seq
    (d / "image_2").mkdir(parents=True)
    (d / "semantic_2").mkdir()
    rng = np.random.default_rng(int(seq))
    for i in range(n):
        raw = np.full((h, w), 40, np.uint16)
        raw[:, w // 2:] = 50
        raw[: h // 4] = 0
        rgb = np.zeros((h, w, 3), np.uint8)
        rgb[raw == 40] = (60, 60, 60)
        rgb[raw == 50] = (200, 120, 40)
        rgb[raw == 0] = (120, 160, 230)
        rgb = np.clip(rgb + rng.integers(-10, 10, rgb.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / "image_2" / f"{5 * i:06d}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(d / "semantic_2" / f"{5 * i:06d}.png"), raw)


def _args(data, out, iters: int, *extra: str) -> list[str]:
    return ["train-seg", "--data", str(data), "--out", str(out), "--sequences", "00",
            "--val", "10", "--iters", str(iters), "--size", "32x64", "--batch-size", "2",
            "--save-every", "1", "--threads", "1", "--no-progress", *extra]


def test_train_seg_smoke_resume_and_export(tmp_path, capsys):
    _sequence(tmp_path, "00")
    _sequence(tmp_path, "10", n=2)
    run = tmp_path / "run"
    assert main(_args(tmp_path, run, 2)) == 0
    state = torch.load(run / "latest.pth", weights_only=True)
    assert state["cur_itrs"] == 2 and state["train_config"]["scale"] == 0.5
    # Without --resume an existing run is refused; a changed setting is refused on resume.
    assert main(_args(tmp_path, run, 3)) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(_args(tmp_path, run, 3, "--resume", "--seed", "1")) == 2
    assert "seed" in capsys.readouterr().err
    assert main(_args(tmp_path, run, 3, "--resume")) == 0
    state = torch.load(run / "latest.pth", weights_only=True)
    assert state["cur_itrs"] == 3
    with open(run / "log.csv") as f:
        assert [int(r["iter"]) for r in csv.DictReader(f)] == [2, 3]  # each run's last
    data = json.loads((run / "data.json").read_text())
    assert data["frames"] == ["00/000000", "00/000005", "00/000010"]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["n_images"] == 2 and 0.0 <= metrics["miou"] <= 1.0
    # The export is small (float16) and loads both ways, at its training scale.
    exported = run / "segmenter.pt"
    assert exported.stat().st_size < 0.6 * (run / "latest.pth").stat().st_size
    seg = Segmenter.load(exported)
    assert seg.input_scale == 0.5 and seg.label_space == "semantic_kitti"
    model = load_deeplabv3plus(exported, "mobilenet", num_classes=20)
    ref = torch.load(run / "latest.pth", weights_only=True)["model_state"]
    key = "classifier.classifier.3.weight"
    torch.testing.assert_close(model.state_dict()[key], ref[key], atol=1e-3, rtol=1e-3)
    out = seg(np.zeros((50, 90, 3), np.uint8))
    assert out.shape == (50, 90) and out.dtype == np.uint8 and out.max() < 20


def test_segmenter_maps_cityscapes_models_and_detects_the_architecture(tmp_path):
    torch.manual_seed(0)
    cs = build_deeplabv3plus("mobilenet", 19, 16)
    torch.save({"model_state": cs.state_dict(), "cur_itrs": 5}, tmp_path / "cs.pth")
    assert detect_architecture(cs.state_dict(), "x") == ("mobilenet", "cityscapes")
    seg = Segmenter.load(tmp_path / "cs.pth")
    assert seg.label_space == "cityscapes" and seg.input_scale == 1.0
    rgb = np.random.default_rng(0).integers(0, 256, (40, 64, 3), dtype=np.uint8)
    cs_ids = seg.logits(rgb).argmax(0).numpy()
    np.testing.assert_array_equal(seg(rgb), CITYSCAPES_TO_TRAIN[cs_ids])
    bad = {k: v for k, v in cs.state_dict().items() if k != "classifier.classifier.3.weight"}
    with pytest.raises(ValueError, match="classifier.classifier.3.weight"):
        detect_architecture(bad, "bad.pth")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        Segmenter.load(tmp_path / "nope.pt")
