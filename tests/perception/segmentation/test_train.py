"""The minimal segmentation training loop: data pairing, checkpoint format, resume."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from perception.segmentation.deeplab import load_deeplabv3plus, segment
from perception.segmentation.train import TrainConfig, find_pairs, main, train


def _dataset(root, n: int = 2, h: int = 40, w: int = 48):
    img_dir, lbl_dir = root / "image_2", root / "semantic_2"
    img_dir.mkdir()
    lbl_dir.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        raw = np.full((h, w), 40, np.uint16)  # road
        raw[:, w // 2:] = 50  # building
        raw[:4] = 0  # unlabelled: ignored
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(lbl_dir / f"{i:06d}.png"), raw)
    cv2.imwrite(str(img_dir / "999999.png"), rgb)  # no label: skipped
    return img_dir, lbl_dir


def test_train_writes_loadable_checkpoint_and_resumes(tmp_path):
    img_dir, lbl_dir = _dataset(tmp_path)
    assert [p.stem for p, _ in find_pairs(img_dir, lbl_dir)] == ["000000", "000001"]
    cfg = TrainConfig(images=img_dir, labels=lbl_dir, out=tmp_path / "run", iters=1,
                      batch_size=2, crop=(32, 48), save_every=1, progress=False)
    ckpt = train(cfg)
    state = torch.load(ckpt, weights_only=True)
    assert state["cur_itrs"] == 1 and set(state) >= {"model_state", "optimizer_state",
                                                     "scheduler_state", "best_score"}
    first = state["model_state"]["classifier.classifier.3.weight"].clone()
    # Rerun with more iterations: resumes at 1, does not start again.
    train(TrainConfig(**{**cfg.__dict__, "iters": 2}))
    state = torch.load(ckpt, weights_only=True)
    assert state["cur_itrs"] == 2
    assert not torch.equal(first, state["model_state"]["classifier.classifier.3.weight"])
    model = load_deeplabv3plus(ckpt, "mobilenet", num_classes=20)
    labels = segment(model, np.zeros((40, 48, 3), np.uint8))
    assert labels.shape == (40, 48) and labels.max() < 20


def test_bad_dirs_are_clear_errors(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with pytest.raises(ValueError, match="no image"):
        find_pairs(tmp_path / "a", tmp_path / "b")
    with pytest.raises(SystemExit) as e:
        main(["--images", str(tmp_path / "nope"), "--labels", str(tmp_path / "b"),
              "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "nope" in capsys.readouterr().err


def test_init_and_domain_randomisation(tmp_path):
    img_dir, lbl_dir = _dataset(tmp_path)
    base = TrainConfig(images=img_dir, labels=lbl_dir, out=tmp_path / "a", iters=1,
                       batch_size=2, crop=(32, 48), save_every=1, progress=False, lr=0.0)
    first = train(base)
    # lr 0: one step from the init leaves the init's weights, so the init was loaded.
    cfg = TrainConfig(**{**base.__dict__, "out": tmp_path / "b", "init": first,
                         "randomize": True})
    second = train(cfg)
    a = torch.load(first, weights_only=True)["model_state"]
    b = torch.load(second, weights_only=True)
    assert b["train_config"]["randomize"] is True
    w = "classifier.classifier.3.weight"
    assert torch.allclose(a[w], b["model_state"][w])


def test_randomize_is_photometric_and_seeded():
    from perception.segmentation.augment import DomainRandomization, randomize

    rgb = np.random.default_rng(1).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    a = randomize(rgb, np.random.default_rng(5), DomainRandomization(p=1.0))
    b = randomize(rgb, np.random.default_rng(5), DomainRandomization(p=1.0))
    assert a.shape == rgb.shape and a.dtype == np.uint8 and np.array_equal(a, b)
    assert np.abs(a.astype(int) - rgb).mean() > 5  # it changed the image
    same = randomize(rgb, np.random.default_rng(5), DomainRandomization(p=0.0))
    assert np.array_equal(same, rgb)
    with pytest.raises(ValueError):
        DomainRandomization(jpeg_quality=(90, 10))
