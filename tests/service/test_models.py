"""``service.models.load_segmenter``: which segmentation model the service runs, and how."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.segmentation.deeplab import build_deeplabv3plus
from perception.segmentation.segmenter import Segmenter, export_segmenter
from service import models as models_module
from service.models import load_segmenter
from service.settings import ServiceSettings


def _exported(tmp_path, num_classes: int, input_scale: float):
    torch.manual_seed(0)
    raw = tmp_path / f"raw{num_classes}.pt"
    torch.save(build_deeplabv3plus("mobilenet", num_classes=num_classes).state_dict(), raw)
    return export_segmenter(raw, tmp_path / f"seg{num_classes}.pt", input_scale=input_scale)


def test_the_checkpoint_decides_scale_and_label_space(tmp_path) -> None:
    path = _exported(tmp_path, 19, input_scale=0.25)
    seg, err = load_segmenter(ServiceSettings(seg_weights=path))
    assert err is None and isinstance(seg, Segmenter)
    assert (seg.input_scale, seg.label_space) == (0.25, "cityscapes")
    # Cityscapes ids come back as SemanticKITTI train ids at the image's full size.
    out = seg(np.random.default_rng(0).integers(0, 255, (40, 96, 3), dtype=np.uint8))
    assert out.shape == (40, 96) and out.dtype == np.uint8 and int(out.max()) < 20


def test_no_segmenter_and_missing_default(tmp_path, monkeypatch) -> None:
    seg, err = load_segmenter(ServiceSettings(segmenter=False))
    assert seg is None and "--no-segmenter" in err
    missing = tmp_path / "segmenter.pt"
    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(tmp_path))
    seg, err = load_segmenter(ServiceSettings())
    assert seg is None and str(missing) in err


def test_a_broken_configured_checkpoint_is_an_error(tmp_path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises((ValueError, RuntimeError), match="bad.pt"):
        load_segmenter(ServiceSettings(seg_weights=bad))


def test_warm_up_runs_inpainter_and_segmenter_once() -> None:
    from perception.grid import GridSpec
    from planning.pipeline import Models

    calls: list[tuple] = []
    models = Models(
        inpainter=lambda classes, mask: calls.append(("inpaint", classes.shape, int(mask.sum()))),
        segmenter=lambda rgb: calls.append(("segment", rgb.shape, rgb.dtype)),
    )
    grid = GridSpec(0.0, 6.4, -3.2, 3.2, 0.2)  # 32 x 32
    models_module.warm_up(models, grid)
    assert calls == [("inpaint", (32, 32), 512), ("segment", (96, 320, 3), np.dtype(np.uint8))]
    models_module.warm_up(Models(), grid)  # nothing loaded: A* only, no error


def test_runtime_setting_picks_the_inpainting_runtime(tiny_weights, monkeypatch) -> None:
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    from service.models import load_inpainter, warm_up

    monkeypatch.setenv("IMAGINE_RUNTIME", "onnx")
    settings = ServiceSettings(weights=tiny_weights, warmup=False)
    assert settings.runtime == "onnx"
    inp, err = load_inpainter(settings)
    assert err is None and inp.runtime == "onnx"
    torch_inp, _ = load_inpainter(settings.model_copy(update={"runtime": "torch"}))
    from perception.grid import DEFAULT_GRID
    from planning.pipeline import Models

    # Warm-up exports the graph for the service grid's working shape, so no request pays it.
    warm_up(Models(inpainter=inp, inpainter_error=None), DEFAULT_GRID)
    assert set(inp.network.sessions) == {(128, 128)}
    classes = np.zeros(DEFAULT_GRID.shape, np.uint8)
    classes[100:140, :] = 9
    mask = np.ones(DEFAULT_GRID.shape, bool)
    a, b = inp(classes, mask), torch_inp(classes, mask)
    assert np.array_equal(a.classes, b.classes)
    np.testing.assert_allclose(a.obstacle_prob, b.obstacle_prob, atol=1e-5)
    monkeypatch.setenv("IMAGINE_RUNTIME", "tensorrt")
    with pytest.raises(ValueError, match="runtime"):
        ServiceSettings()
