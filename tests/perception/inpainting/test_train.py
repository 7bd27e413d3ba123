import csv

import numpy as np
import pytest
import torch

from perception.inpainting.config import InpaintConfig
from perception.inpainting.infer import Inpainter
from perception.inpainting.losses import class_weights, masked_ce
from perception.inpainting.train import RunOptions, TrainConfig, lr_at, train

QUIET = RunOptions(progress=False)


def test_smoke_training_loss_decreases(tiny_pairs, tmp_path):
    cfg = TrainConfig(epochs=12, batch=2, size=32, lr=2e-3, model=InpaintConfig(width=8))
    result = train(tiny_pairs, tmp_path / "run", cfg, QUIET)
    losses = [r["loss_total"] for r in result["rows"]]
    assert len(losses) == 12
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])
    with open(tmp_path / "run" / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12 and float(rows[-1]["val_miou"]) >= 0
    # the best export loads through the inference API
    inp = Inpainter.load(tmp_path / "run" / "inpaint.pt")
    assert inp.pool_factor == 1 and inp.config.width == 8


@pytest.mark.parametrize("adversarial", [False, True])
def test_resume_equals_uninterrupted(tmp_path, adversarial):
    from .conftest import write_pairs

    data = tmp_path / "pairs"
    write_pairs(data, {"00": 5, "10": 1}, size=32)
    cfg = TrainConfig(
        epochs=2, batch=2, size=32, model=InpaintConfig(width=4), adversarial=adversarial,
        critic_width=4,
    )
    full = train(data, tmp_path / "a", cfg, QUIET)
    part = train(data, tmp_path / "b", cfg, RunOptions(progress=False, max_steps=2))
    assert part["step"] == 2 and part["rows"] == []  # stopped inside the first epoch
    rest = train(data, tmp_path / "b", cfg, QUIET, resume=True)
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == 6
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]

    assert strip(full["rows"]) == strip(rest["rows"])


def test_init_starts_from_other_weights_with_their_config(tiny_pairs, tmp_path):
    first = TrainConfig(epochs=1, batch=4, size=32, model=InpaintConfig(width=4))
    train(tiny_pairs, tmp_path / "a", first, QUIET)
    src = tmp_path / "a" / "inpaint.pt"
    # --width 8 asked for, but the init file's width-4 network is what trains
    cfg = TrainConfig(
        epochs=1, batch=4, size=32, model=InpaintConfig(width=8, pool="obstacle"), init=str(src),
        select="obstacle_iou",
    )
    train(tiny_pairs, tmp_path / "b", cfg, RunOptions(progress=False, max_steps=0))
    start = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert start["step"] == 0 and start["train_config"]["model"]["width"] == 4
    assert start["train_config"]["model"]["pool"] == "obstacle"  # pooling: this run's choice
    ref = torch.load(src, weights_only=True)["model"]
    for key, value in ref.items():
        assert torch.equal(value, start["model"][key]), key
    trained = train(tiny_pairs, tmp_path / "c", cfg, QUIET)
    assert trained["step"] > 0
    meta = torch.load(tmp_path / "c" / "inpaint.pt", weights_only=True)["meta"]
    assert meta["select"] == "obstacle_iou" and meta["init"] == str(src)
    with pytest.raises(ValueError, match="--select"):
        TrainConfig(select="loss")
    with pytest.raises(FileNotFoundError):
        train(tiny_pairs, tmp_path / "d", TrainConfig(init=str(tmp_path / "none.pt")), QUIET)


def test_init_adds_prior_channels_at_zero_weight(tiny_pairs, tmp_path):
    first = TrainConfig(epochs=1, batch=4, size=32, model=InpaintConfig(width=4))
    train(tiny_pairs, tmp_path / "a", first, QUIET)
    src = tmp_path / "a" / "inpaint.pt"
    cfg = TrainConfig(
        epochs=2, batch=2, size=32, init=str(src), model=InpaintConfig(prior=True),
        lr_schedule="cosine", lr_min=1e-5, grad_clip=1.0,
    )  # fmt: skip
    train(tiny_pairs, tmp_path / "b", cfg, RunOptions(progress=False, max_steps=0))
    start = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert start["train_config"]["model"]["prior"] is True
    key = "coarse.encoder.0.conv.weight"
    old = torch.load(src, weights_only=True)["model"][key]
    assert start["model"][key].shape[1] == old.shape[1] + 20
    assert torch.equal(start["model"][key][:, : old.shape[1]], old)
    assert not start["model"][key][:, old.shape[1] :].any()
    done = train(tiny_pairs, tmp_path / "c", cfg, QUIET)
    assert done["step"] == 4
    ck = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)
    assert ck["model"][key][:, old.shape[1] :].any()  # the prior weights learned something
    inp = Inpainter.load(tmp_path / "c" / "inpaint.pt")
    assert inp.config.prior
    res = inp(np.where(np.eye(32, dtype=bool), 9, 0).astype(np.uint8), np.ones((32, 32), bool))
    assert (res.classes > 0).all()


def test_cosine_learning_rate():
    cfg = TrainConfig(lr=1e-3, lr_schedule="cosine", lr_min=1e-5)
    assert lr_at(cfg, 0, 101) == pytest.approx(1e-3)
    assert lr_at(cfg, 50, 101) == pytest.approx((1e-3 + 1e-5) / 2)
    assert lr_at(cfg, 100, 101) == pytest.approx(1e-5)
    lrs = [lr_at(cfg, s, 101) for s in range(101)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))
    assert lr_at(TrainConfig(lr=3e-4), 70, 101) == 3e-4
    with pytest.raises(ValueError, match="--lr-schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="--lr-min"):
        TrainConfig(lr=1e-4, lr_min=1e-3)
    with pytest.raises(ValueError, match="--grad-clip"):
        TrainConfig(grad_clip=-1.0)


def test_existing_run_needs_resume(tiny_pairs, tmp_path):
    cfg = TrainConfig(epochs=1, batch=4, size=32, model=InpaintConfig(width=4))
    train(tiny_pairs, tmp_path / "run", cfg, RunOptions(progress=False, max_steps=1))
    with pytest.raises(ValueError, match="--resume"):
        train(tiny_pairs, tmp_path / "run", cfg, QUIET)
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        train(tiny_pairs, tmp_path / "other", cfg, QUIET, resume=True)
    with pytest.raises(ValueError, match="--size"):
        train(tiny_pairs, tmp_path / "x", TrainConfig(size=12, model=InpaintConfig(width=4)), QUIET)


def test_class_weights_and_masked_ce():
    counts = np.zeros(20)
    counts[9], counts[13], counts[1] = 900, 90, 10
    w = class_weights(counts)
    assert w[9 - 1] < w[13 - 1] < w[1 - 1]
    assert np.isclose((counts[1:] / counts.sum() * w).sum(), 1.0, atol=1e-3)
    assert w[2 - 1] == 1.0  # absent class
    assert class_weights(counts, clip=(0.1, 2.0)).max() <= 2.0
    mf = class_weights(counts, "median_freq")
    assert np.isclose(mf[13 - 1], 1.0)
    logits = torch.zeros(1, 19, 1, 3)
    logits[0, 8, 0, 0] = 10.0  # confident road at cell 0
    target = torch.tensor([[[9, 13, 0]]])
    region = torch.tensor([[[True, False, True]]])
    loss = masked_ce(logits, target, region, torch.ones(19))
    assert loss < 1e-3  # only cell 0 counts: cell 1 outside region, cell 2 without truth
    empty = masked_ce(logits, target, torch.zeros_like(region), torch.ones(19))
    assert float(empty) == 0.0
