"""The torch.compile runtime computes what the eager network computes, and says what it needs
when the machine has no C++ compiler."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.infer import Inpainter
from perception.inpainting.model import InpaintNet

from .conftest import make_pair

needs_cxx = pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None,
    reason="torch.compile needs a C++ compiler",
)


@pytest.fixture
def export(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    config = InpaintConfig(arch="unet", width=4, levels=3, prior=True)
    path = tmp_path / "inpaint.pt"
    save_export(path, InpaintNet(config), config, {"pool_factor": 2, "name": "tiny"})
    return path


@needs_cxx
def test_inpainter_on_compile_matches_eager(export: Path) -> None:
    eager = Inpainter.load(export)
    compiled = Inpainter.load(export, runtime="compile")
    assert compiled.runtime == "compile" and compiled.version == eager.version
    for seed in range(2):  # the same compiled graph on a second input: nothing frozen
        pair = make_pair(64, np.random.default_rng(seed))
        a = eager(pair["input"], pair["mask"], return_probs=True)
        b = compiled(pair["input"], pair["mask"], return_probs=True)
        assert np.array_equal(a.classes, b.classes)
        np.testing.assert_allclose(b.obstacle_prob, a.obstacle_prob, atol=1e-5)
        np.testing.assert_allclose(b.probs, a.probs, atol=1e-5)


def test_compile_without_a_compiler_says_so(export: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.setenv("CXX", "no-such-cxx")
    with pytest.raises(RuntimeError, match="needs a C.. compiler.*'no-such-cxx' not found"):
        Inpainter.load(export, runtime="compile")
    with pytest.raises(ValueError, match="fp32 only"):
        Inpainter.load(export, runtime="compile", precision="bf16")
