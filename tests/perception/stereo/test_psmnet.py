"""PSMNet: the released key layout, upstream file formats, loading, padding, bad checkpoints."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from torch import nn

from perception.stereo.psmnet import PSMNet, load_psmnet, prepare_pair, psmnet_disparity

MAXDISP = 16  # keeps the 3-D part tiny; the weights do not depend on it


def _randomise_bn(model: nn.Module, seed: int = 0) -> None:
    """Give BatchNorm non-trivial statistics so that eval-mode outputs depend on them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.num_batches_tracked.fill_(1234)


@pytest.fixture(scope="module")
def model() -> PSMNet:
    torch.manual_seed(0)
    m = PSMNet(MAXDISP, align_corners=True)
    _randomise_bn(m)
    return m.eval()


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (250, 244, 3), dtype=np.uint8)  # pads to 256 x 256
    return left, np.roll(left, -3, axis=1)


def _save_upstream(model: PSMNet, path, monkeypatch, with_counter: bool = True) -> None:
    """As the released files: {'state_dict': module.-prefixed, ...}, legacy serialisation,
    storages tagged as CUDA tensors (as saved from a GPU)."""
    state = {f"module.{k}": v for k, v in model.state_dict().items()
             if with_counter or not k.endswith("num_batches_tracked")}
    with monkeypatch.context() as mp:
        mp.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        torch.save({"epoch": 300, "state_dict": state, "train_loss": 0.42}, path,
                   _use_new_zipfile_serialization=False)


def test_key_layout_and_size():
    m = PSMNet(192)
    sd = m.state_dict()
    assert sum(p.numel() for p in m.parameters()) == 5_224_768
    # 514 entries = 429 weights / BN statistics + one num_batches_tracked per BN layer (85).
    assert len(sd) == 514
    counters = [k for k in sd if k.endswith("num_batches_tracked")]
    assert len(counters) == 85 == sum(isinstance(x, nn.BatchNorm2d | nn.BatchNorm3d)
                                      for x in m.modules())
    for key, shape in {
        "feature_extraction.firstconv.0.0.weight": (32, 3, 3, 3),
        "feature_extraction.layer2.0.downsample.0.weight": (64, 32, 1, 1),
        "feature_extraction.layer4.2.conv2.0.weight": (128, 128, 3, 3),
        "feature_extraction.branch1.1.0.weight": (32, 128, 1, 1),
        "feature_extraction.lastconv.2.weight": (32, 128, 1, 1),
        "dres0.0.0.weight": (32, 64, 3, 3, 3),
        "dres2.conv5.0.weight": (64, 64, 3, 3, 3),
        "dres4.conv6.1.running_var": (32,),
        "classif3.2.weight": (1, 32, 3, 3, 3),
    }.items():
        assert tuple(sd[key].shape) == shape, key
    assert not any("disp" in k for k in sd)  # the regression's disparity ramp is not a weight


def test_upstream_checkpoint_loads_with_identical_output(model, pair, tmp_path, monkeypatch):
    path = tmp_path / "pretrained_model_KITTI2015.tar"
    _save_upstream(model, path, monkeypatch)
    # The file really is CUDA-tagged: without map_location it cannot load on this machine.
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(path, weights_only=True)
    loaded = load_psmnet(path, maxdisp=MAXDISP, align_corners=True, device="cpu")
    assert not loaded.training
    assert next(loaded.parameters()).device.type == "cpu"
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    left, right = pair
    out = psmnet_disparity(loaded, left, right)
    assert out.shape == left.shape[:2] and out.dtype == np.float32
    np.testing.assert_array_equal(out, psmnet_disparity(model, left, right))
    assert np.all((out >= 0) & (out <= MAXDISP - 1))


def test_checkpoint_without_batch_counters_loads(model, tmp_path, monkeypatch):
    path = tmp_path / "old.tar"
    _save_upstream(model, path, monkeypatch, with_counter=False)
    loaded = load_psmnet(path, maxdisp=MAXDISP)
    w = "dres2.conv5.1.running_mean"
    assert torch.equal(loaded.state_dict()[w], model.state_dict()[w])


def test_align_corners_option_reaches_both_upsamplings(model):
    """The flag changes the pyramid upsampling and the cost-volume upsampling."""
    other = PSMNet(MAXDISP, align_corners=False)
    other.load_state_dict(model.state_dict())
    other.eval()
    x = torch.randn(1, 3, 256, 256, generator=torch.Generator().manual_seed(0))
    cost = torch.randn(1, 1, MAXDISP // 4, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        fa, fb = model.feature_extraction(x), other.feature_extraction(x)
        da, db = model._regress(cost, (256, 256)), other._regress(cost, (256, 256))
    assert (fa - fb).abs().max() > 1e-4
    assert (da - db).abs().max() > 1e-3
    assert da.shape == (1, 1, 256, 256) and float(da.min()) >= 0 and float(da.max()) <= 15


def test_padding_top_and_right(pair):
    left, right = pair
    lt, rt, top, rpad = prepare_pair(left, right)
    assert lt.shape == rt.shape == (1, 3, 256, 256) and (top, rpad) == (6, 12)
    assert torch.all(lt[0, :, :top] == 0) and torch.all(lt[0, :, :, -rpad:] == 0)
    want = (left[0, 0, 0] / 255.0 - 0.485) / 0.229
    assert lt[0, 0, top, 0].item() == pytest.approx(want, abs=1e-6)
    small = np.zeros((100, 300, 3), np.uint8)  # too small for the pyramid: padded to 256
    assert prepare_pair(small, small)[0].shape == (1, 3, 256, 304)
    with pytest.raises(ValueError, match="differ in size"):
        prepare_pair(left, right[:, :-1])
    with pytest.raises(ValueError, match="uint8"):
        prepare_pair(left.astype(np.float32), right)


def test_bad_arguments(model):
    with pytest.raises(ValueError, match="multiple of 16"):
        PSMNet(100)
    x = torch.zeros(1, 3, 240, 256)
    with pytest.raises(ValueError, match="multiple of 16"):
        model(x, x)


class _NotWeights:
    pass


def test_bad_checkpoints_fail_naming_file_and_key(model, tmp_path, monkeypatch):
    state = {f"module.{k}": v for k, v in model.state_dict().items()}

    missing = dict(state)
    del missing["module.dres2.conv5.0.weight"]
    p = tmp_path / "missing.tar"
    torch.save({"state_dict": missing}, p)
    with pytest.raises(ValueError, match=r"missing\.tar.*missing key 'dres2\.conv5\.0\.weight'"):
        load_psmnet(p, maxdisp=MAXDISP)

    shaped = dict(state)
    shaped["module.classif3.2.weight"] = torch.zeros(2, 32, 3, 3, 3)
    p = tmp_path / "shape.tar"
    torch.save({"state_dict": shaped}, p)
    with pytest.raises(ValueError, match=r"shape\.tar.*'classif3\.2\.weight' has shape"):
        load_psmnet(p, maxdisp=MAXDISP)

    extra = dict(state, **{"module.classif4.2.weight": torch.zeros(1)})
    p = tmp_path / "extra.tar"
    torch.save({"state_dict": extra}, p)
    with pytest.raises(ValueError, match=r"extra\.tar.*unexpected key 'classif4\.2\.weight'"):
        load_psmnet(p, maxdisp=MAXDISP)

    p = tmp_path / "nokey.tar"
    torch.save({"weights": 1}, p)
    with pytest.raises(ValueError, match=r"nokey\.tar.*'state_dict'"):
        load_psmnet(p)

    p = tmp_path / "garbage.tar"
    p.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match=r"garbage\.tar"):
        load_psmnet(p)

    p = tmp_path / "pickle.tar"
    torch.save({"state_dict": state, "extra": _NotWeights()}, p, pickle_module=pickle)
    with pytest.raises(ValueError, match=r"pickle\.tar.*weights-only"):
        load_psmnet(p)

    with pytest.raises(FileNotFoundError, match="nothere"):
        load_psmnet(tmp_path / "nothere.tar")
