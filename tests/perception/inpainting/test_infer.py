from pathlib import Path

import numpy as np
import pytest
import torch

from perception.inpainting import infer
from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.infer import Inpainter
from perception.inpainting.model import InpaintNet
from perception.labels import OBSTACLE_TRAIN

from .conftest import make_pair

TINY = InpaintConfig(width=4)


@pytest.fixture
def export(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    path = tmp_path / "inpaint.pt"
    save_export(path, InpaintNet(TINY), TINY, {"pool_factor": 2, "name": "tiny"})
    return path


@pytest.mark.parametrize("shape", [(64, 64), (48, 80), (50, 38)])
def test_call_keeps_observed_fills_mask_leaves_outside(export, shape):
    inp = Inpainter.load(export)
    rng = np.random.default_rng(0)
    size = max(shape)
    pair = make_pair(size, rng)
    classes = pair["input"][: shape[0], : shape[1]]
    mask = pair["mask"][: shape[0], : shape[1]]
    res = inp(classes, mask, return_probs=True)
    known = classes > 0
    hole = mask & ~known
    outside = ~known & ~hole
    assert res.classes.shape == shape and res.classes.dtype == np.uint8
    assert np.array_equal(res.classes[known], classes[known])
    assert (res.classes[hole] > 0).all()
    assert (res.classes[outside] == 0).all()
    p = res.obstacle_prob
    assert p.dtype == np.float32 and p.shape == shape
    assert np.array_equal(p[known], OBSTACLE_TRAIN[classes[known]].astype(np.float32))
    assert np.isnan(p[outside]).all()
    assert ((p[hole] >= 0) & (p[hole] <= 1)).all()
    assert res.probs.shape == (19, *shape)
    assert np.allclose(res.probs[:, hole].sum(0), 1, atol=1e-4)
    # the obstacle probability is the sum of the obstacle classes' probabilities
    assert np.allclose(res.probs[OBSTACLE_TRAIN[1:]][:, hole].sum(0), p[hole], atol=1e-5)


def test_pool_factor_one_and_nearest_upsampling(export):
    inp = Inpainter.load(export)
    pair = make_pair(32, np.random.default_rng(1))
    fine = inp(pair["input"], pair["mask"])  # pooled by 2
    same = inp(pair["input"], pair["mask"], pool_factor=1)
    assert fine.classes.shape == same.classes.shape == (32, 32)
    # with pooling, unobserved cells of one 2x2 block that are in the mask share a class
    hole = pair["mask"] & (pair["input"] == 0)
    blocks = np.where(hole, fine.classes, 0).reshape(16, 2, 16, 2).transpose(0, 2, 1, 3)
    for blk, hb in zip(
        blocks.reshape(-1, 4), hole.reshape(16, 2, 16, 2).transpose(0, 2, 1, 3).reshape(-1, 4),
        strict=True,
    ):
        assert len(set(blk[hb].tolist())) <= 1


def test_name_version_and_input_errors(export):
    inp = Inpainter.load(export)
    assert inp.name == "tiny" and len(inp.version) == 12
    with pytest.raises(ValueError, match="mask shape"):
        inp(np.zeros((8, 8), np.uint8), np.zeros((8, 4), bool))
    with pytest.raises(ValueError, match="train ids"):
        inp(np.full((8, 8), 25, np.uint8), np.zeros((8, 8), bool))
    with pytest.raises(ValueError, match="2-D"):
        inp(np.zeros((2, 8, 8), np.uint8), np.zeros((2, 8, 8), bool))


def test_missing_file_and_default(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        Inpainter.load(tmp_path / "nope.pt")
    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(tmp_path / "weights"))
    with pytest.raises(FileNotFoundError, match="inpaint.pt") as exc:
        Inpainter.default()
    assert str(tmp_path / "weights" / "inpaint.pt") in str(exc.value)
    assert "IMAGINE_WEIGHTS_DIR" in str(exc.value)
    assert Path(infer.__file__).resolve().parents[2].joinpath("weights").name == "weights"


def test_corrupt_file(tmp_path):
    bad = tmp_path / "random.pt"
    bad.write_bytes(np.random.default_rng(0).bytes(2048))
    with pytest.raises(ValueError, match=r"random\.pt.*not a readable"):
        Inpainter.load(bad)


def test_renamed_key_and_shape_mismatch(export, tmp_path):
    obj = torch.load(export, weights_only=True)
    key = next(iter(obj["model"]))
    renamed = dict(obj, model={("x" + k if k == key else k): v for k, v in obj["model"].items()})
    path = tmp_path / "renamed.pt"
    torch.save(renamed, path)
    with pytest.raises(ValueError, match=rf"renamed\.pt.*missing key '{key}'"):
        Inpainter.load(path)
    extra = dict(obj, model={**obj["model"], "extra.weight": torch.zeros(1)})
    torch.save(extra, path)
    with pytest.raises(ValueError, match="unexpected key 'extra.weight'"):
        Inpainter.load(path)
    wide = dict(obj, config=InpaintConfig(width=6).to_dict())
    torch.save(wide, path)
    with pytest.raises(ValueError, match=r"has shape .* the model expects"):
        Inpainter.load(path)
    torch.save({"model": obj["model"]}, path)
    with pytest.raises(ValueError, match="no 'config'"):
        Inpainter.load(path)


def test_bf16_precision_keeps_the_contract(export):
    inp = Inpainter.load(export, precision="bf16")
    pair = make_pair(32, np.random.default_rng(2))
    res = inp(pair["input"], pair["mask"])
    known = pair["input"] > 0
    hole = pair["mask"] & ~known
    assert np.array_equal(res.classes[known], pair["input"][known])
    assert (res.classes[hole] > 0).all()
    assert np.isfinite(res.obstacle_prob[hole]).all()
    with pytest.raises(ValueError, match="precision"):
        Inpainter.load(export, precision="fp16")
