"""``IMAGINE_WEIGHTS_DIR``: one folder replaces the source tree's ``weights/`` for every default
checkpoint, read when the default is asked for (not when the modules were imported)."""

from __future__ import annotations

from pathlib import Path

import pytest

import perception.inpainting.infer as infer
import perception.segmentation.segmenter as segmenter_mod
from perception.inpainting.calibration import sidecar_path
from perception.weights_dir import SOURCE_WEIGHTS_DIR, WEIGHTS_DIR_ENV, weights_dir
from service.models import load_inpainter, load_segmenter
from service.settings import ServiceSettings


def test_unset_or_empty_means_the_source_tree(monkeypatch) -> None:
    monkeypatch.delenv(WEIGHTS_DIR_ENV, raising=False)
    assert weights_dir() == SOURCE_WEIGHTS_DIR
    assert Path(infer.__file__).resolve().parents[2] / "weights" == SOURCE_WEIGHTS_DIR
    assert infer.default_weights() == infer.DEFAULT_WEIGHTS == SOURCE_WEIGHTS_DIR / "inpaint.pt"
    monkeypatch.setenv(WEIGHTS_DIR_ENV, "  ")
    assert segmenter_mod.DEFAULT_SEGMENTER_WEIGHTS == SOURCE_WEIGHTS_DIR / "segmenter.pt"


def test_the_variable_is_read_at_call_time(tmp_path, monkeypatch) -> None:
    # The modules were imported long before; the defaults still follow the variable.
    monkeypatch.setenv(WEIGHTS_DIR_ENV, str(tmp_path))
    assert tmp_path / "inpaint.pt" == infer.DEFAULT_WEIGHTS
    assert sidecar_path(infer.default_weights()) == tmp_path / "inpaint.calibration.json"
    assert segmenter_mod.default_segmenter_weights() == tmp_path / "segmenter.pt"
    from perception.segmentation.segmenter import DEFAULT_SEGMENTER_WEIGHTS

    assert tmp_path / "segmenter.pt" == DEFAULT_SEGMENTER_WEIGHTS
    with pytest.raises(AttributeError):
        _ = infer.NO_SUCH_NAME


def test_missing_files_are_named_in_that_folder(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv(WEIGHTS_DIR_ENV, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=WEIGHTS_DIR_ENV) as exc:
        infer.Inpainter.default()
    assert str(tmp_path / "inpaint.pt") in str(exc.value)
    segmenter_mod._default_cached.cache_clear()
    with pytest.raises(FileNotFoundError) as exc:
        segmenter_mod.default_segmenter()
    assert str(tmp_path / "segmenter.pt") in str(exc.value)
    # The service starts without them and says which file it looked for.
    inp, why = load_inpainter(ServiceSettings(warmup=False))
    assert inp is None and str(tmp_path / "inpaint.pt") in why
    seg, why = load_segmenter(ServiceSettings(warmup=False))
    assert seg is None and str(tmp_path / "segmenter.pt") in why


@pytest.mark.skipif(not (SOURCE_WEIGHTS_DIR / "inpaint.pt").is_file(), reason="no shipped weights")
def test_weights_load_from_that_folder_with_their_calibration(tmp_path, monkeypatch) -> None:
    # The shipped weights that carry a calibration file (the default ships none), under the
    # default's names in the folder.
    for name, src in (("inpaint.pt", "inpaint-deepfill.pt"),
                      ("inpaint.calibration.json", "inpaint-deepfill.calibration.json")):
        (tmp_path / name).symlink_to(SOURCE_WEIGHTS_DIR / src)
    monkeypatch.setenv(WEIGHTS_DIR_ENV, str(tmp_path))
    shipped = infer.Inpainter.load(SOURCE_WEIGHTS_DIR / "inpaint-deepfill.pt")
    moved = infer.Inpainter.default()
    assert moved.version == shipped.version
    assert moved.calibration is not None and moved.calibration == shipped.calibration
    # Without the sidecar in the folder the calibration is not picked up from weights/.
    (tmp_path / "inpaint.calibration.json").unlink()
    assert infer.Inpainter.default().calibration == _meta_calibration(shipped)


def _meta_calibration(inp: infer.Inpainter) -> object:
    """What the checkpoint itself carries (None unless calibrated at export)."""
    from perception.inpainting.calibration import Calibration

    return Calibration.from_meta(inp.meta)
