"""DeepLabv3+: the VainF key layout, its checkpoint format, loading, strides, bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from perception.segmentation.deeplab import (
    build_deeplabv3plus,
    load_deeplabv3plus,
    normalise_image,
    segment,
)


def _randomise_bn(model: nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)


def _save_vainf(model: nn.Module, path, legacy: bool = False) -> None:
    """As VainF's ``save_ckpt``: model_state + optimizer/scheduler state + numpy best_score."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=0.1, momentum=0.9)
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()  # creates momentum buffers as in a real checkpoint; zero grads leave weights
    for p in params:
        p.grad = None
    sched = torch.optim.lr_scheduler.PolynomialLR(opt, total_iters=30000, power=0.9)
    torch.save({"cur_itrs": 30000, "model_state": model.state_dict(),
                "optimizer_state": opt.state_dict(), "scheduler_state": sched.state_dict(),
                "best_score": np.float64(0.721)}, path,
               _use_new_zipfile_serialization=not legacy)


@pytest.fixture(scope="module")
def mobilenet() -> nn.Module:
    torch.manual_seed(0)
    m = build_deeplabv3plus("mobilenet", 19, 16)
    _randomise_bn(m)
    return m.eval()


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (61, 83, 3), dtype=np.uint8)


def test_mobilenet_key_layout(mobilenet):
    sd = mobilenet.state_dict()
    assert len(sd) == 356
    lows = {k.split(".")[2] for k in sd if k.startswith("backbone.low_level_features.")}
    highs = {k.split(".")[2] for k in sd if k.startswith("backbone.high_level_features.")}
    assert lows == {str(i) for i in range(4)} and highs == {str(i) for i in range(4, 18)}
    for key, shape in {
        "backbone.low_level_features.0.0.weight": (32, 3, 3, 3),
        "backbone.low_level_features.3.conv.2.weight": (24, 144, 1, 1),
        "backbone.low_level_features.3.conv.3.running_mean": (24,),
        "backbone.high_level_features.17.conv.2.weight": (320, 960, 1, 1),
        "classifier.project.0.weight": (48, 24, 1, 1),
        "classifier.aspp.convs.0.0.weight": (256, 320, 1, 1),
        "classifier.aspp.convs.3.0.weight": (256, 320, 3, 3),
        "classifier.aspp.convs.4.1.weight": (256, 320, 1, 1),
        "classifier.aspp.project.0.weight": (256, 1280, 1, 1),
        "classifier.classifier.0.weight": (256, 304, 3, 3),
        "classifier.classifier.1.running_var": (256,),
        "classifier.classifier.3.weight": (19, 256, 1, 1),
        "classifier.classifier.3.bias": (19,),
    }.items():
        assert tuple(sd[key].shape) == shape, key


def test_output_stride_sets_dilation_and_feature_size():
    x = torch.zeros(1, 3, 64, 64)
    for os_, rates in ((16, (6, 12, 18)), (8, (12, 24, 36))):
        m = build_deeplabv3plus("mobilenet", 5, os_).eval()
        got = tuple(m.classifier.aspp.convs[i][0].dilation[0] for i in (1, 2, 3))
        assert got == rates and m.output_stride == os_
        with torch.no_grad():
            low, high = m.backbone(x)
            assert m(x).shape == (1, 5, 64, 64)
        # MobileNet's unpadded stride-2 stem loses a pixel: 64 -> 31 -> 16 / 8 / 4.
        assert low.shape[-1] == 16 and high.shape[-1] == 64 // os_
    # ResNet-101 at OS 8 (OS 16 is covered by the round-trip test below).
    m = build_deeplabv3plus("resnet101", 5, 8).eval()
    assert m.backbone.layer3[0].conv2.stride == (1, 1)
    assert m.backbone.layer3[1].conv2.dilation == (2, 2)
    assert m.backbone.layer4[0].conv2.dilation == (2, 2)
    assert m.backbone.layer4[1].conv2.dilation == (4, 4)
    with torch.no_grad():
        low, high = m.backbone(torch.zeros(1, 3, 32, 32))
    assert low.shape == (1, 256, 8, 8) and high.shape == (1, 2048, 4, 4)


@pytest.fixture(scope="module")
def ref_logits(mobilenet, image) -> torch.Tensor:
    with torch.no_grad():
        return mobilenet(normalise_image(image))


def test_vainf_checkpoint_loads_with_identical_output(mobilenet, image, ref_logits, tmp_path):
    path = tmp_path / "best_deeplabv3plus_mobilenet_cityscapes_os16.pth"
    _save_vainf(mobilenet, path)
    # Plain weights-only loading refuses the numpy best_score: the fixture is the real format.
    with pytest.raises(Exception, match="numpy"):
        torch.load(path, weights_only=True)
    loaded = load_deeplabv3plus(path, "mobilenet", num_classes=19, output_stride=16)
    assert not loaded.training
    with torch.no_grad():
        np.testing.assert_array_equal(loaded(normalise_image(image)).numpy(), ref_logits.numpy())
    labels = segment(loaded, image)
    assert labels.shape == image.shape[:2] and labels.dtype == np.int64
    np.testing.assert_array_equal(labels, ref_logits[0].argmax(0).numpy())
    assert labels.min() >= 0 and labels.max() < 19


def test_numpy1_legacy_checkpoint_loads(mobilenet, image, ref_logits, tmp_path):
    """A file written by numpy 1.x names the scalar reconstructor numpy.core.multiarray."""
    path = tmp_path / "old.pth"
    _save_vainf(mobilenet, path, legacy=True)
    data = path.read_bytes()
    assert b"numpy._core.multiarray\nscalar" in data
    path.write_bytes(data.replace(b"numpy._core.multiarray\nscalar",
                                  b"numpy.core.multiarray\nscalar"))
    loaded = load_deeplabv3plus(path, "mobilenet")
    np.testing.assert_array_equal(segment(loaded, image), ref_logits[0].argmax(0).numpy())


def test_resnet101_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    m = build_deeplabv3plus("resnet101", 19, 16)
    _randomise_bn(m)
    m.eval()
    sd = m.state_dict()
    assert "backbone.conv1.weight" in sd and "backbone.layer3.22.conv3.weight" in sd
    assert "backbone.layer4.0.downsample.0.weight" in sd and not any("fc." in k for k in sd)
    assert m.backbone.layer3[0].conv2.stride == (2, 2)
    assert m.backbone.layer4[0].conv2.stride == (1, 1)
    assert m.backbone.layer4[1].conv2.dilation == (2, 2)
    path = tmp_path / "best_deeplabv3plus_resnet101_cityscapes_os16.pth"
    torch.save({"model_state": sd, "cur_itrs": 1, "best_score": np.float64(0.762)}, path)
    loaded = load_deeplabv3plus(path, "resnet101")
    x = torch.randn(1, 3, 33, 41)
    with torch.no_grad():
        np.testing.assert_array_equal(loaded(x).numpy(), m(x).numpy())
        low, high = loaded.backbone(x)
    assert low.shape[-2:] == (9, 11) and high.shape[-2:] == (3, 3)  # strides 4 and 16


def test_mismatched_checkpoints_fail_naming_file_and_key(mobilenet, tmp_path):
    path = tmp_path / "mnv2.pth"
    _save_vainf(mobilenet, path)
    with pytest.raises(ValueError, match=r"mnv2\.pth: missing key 'backbone\.conv1\.weight'"):
        load_deeplabv3plus(path, "resnet101")
    with pytest.raises(ValueError, match=r"mnv2\.pth: key 'classifier\.classifier\.3\.weight' "
                                         r"has shape \(19, 256, 1, 1\)"):
        load_deeplabv3plus(path, "mobilenet", num_classes=20)
    bad = tmp_path / "other.pth"
    torch.save({"model_state": {"backbone.x": torch.zeros(1)}}, bad)
    with pytest.raises(ValueError, match=r"other\.pth: missing key"):
        load_deeplabv3plus(bad)
    bad = tmp_path / "empty.pth"
    torch.save({"optimizer_state": {}}, bad)
    with pytest.raises(ValueError, match=r"empty\.pth.*'model_state'"):
        load_deeplabv3plus(bad)
    bad = tmp_path / "junk.pth"
    bad.write_bytes(b"\x80\x02junk")
    with pytest.raises(ValueError, match=r"junk\.pth"):
        load_deeplabv3plus(bad)
    with pytest.raises(FileNotFoundError, match="absent"):
        load_deeplabv3plus(tmp_path / "absent.pth")
    with pytest.raises(ValueError, match="backbone"):
        build_deeplabv3plus("vgg")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="output_stride"):
        build_deeplabv3plus("mobilenet", 19, 32)


def test_bare_and_dataparallel_state_dicts_load(mobilenet, image, ref_logits, tmp_path):
    path = tmp_path / "dp.pth"
    torch.save({f"module.{k}": v for k, v in mobilenet.state_dict().items()}, path)
    loaded = load_deeplabv3plus(path)
    np.testing.assert_array_equal(segment(loaded, image), ref_logits[0].argmax(0).numpy())
    with pytest.raises(ValueError, match="uint8"):
        segment(loaded, image.astype(np.float32))
