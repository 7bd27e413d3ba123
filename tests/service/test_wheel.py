"""A wheel (``pip install .``) carries the shipped weights and serves with them: the wheel is
built from this tree, unpacked into a folder outside it and imported from there only."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# The default inpainter (it ships without a calibration file, weights/MODEL_CARD.md), the
# segmenter, and the opt-in networks, one with its calibration.
SHIPPED = ("inpaint.pt", "segmenter.pt", "inpaint-deepfill.pt",
           "inpaint-deepfill.calibration.json", "inpaint-lama.pt")

pytestmark = pytest.mark.slow


def _version(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if not all((ROOT / "weights" / n).is_file() for n in SHIPPED):
        pytest.skip("no shipped weights in this checkout")
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(ROOT)],
        check=True, timeout=300, capture_output=True,
    )
    (whl,) = out.glob("*.whl")
    return whl


def test_the_wheel_holds_the_inference_weights_and_no_training_state(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    for n in SHIPPED:
        assert f"imagine_weights/{n}" in names
    assert not [n for n in names if "checkpoints" in n or n.startswith("tests/")]
    assert "service/samples/scan.bin" in names


def test_an_unpacked_wheel_serves_with_the_shipped_weights(wheel: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import perception, service.models as m, service.settings as s\n"
        "from perception.weights_dir import weights_dir\n"
        f"assert perception.__file__.startswith({str(site)!r}), perception.__file__\n"
        f"assert weights_dir() == __import__('pathlib').Path({str(site / 'imagine_weights')!r})\n"
        "models = m.load_models(s.ServiceSettings(warmup=False))\n"
        "assert models.inpainter is not None, models.inpainter_error\n"
        f"assert models.inpainter.version == {_version(ROOT / 'weights' / 'inpaint.pt')!r}\n"
        "assert models.segmenter is not None, models.segmenter_error\n"
        "print('ok', models.inpainter.version)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "IMAGINE_WEIGHTS_DIR")}
    # -I would drop the venv's site-packages; PYTHONPATH first keeps the unpacked wheel ahead
    # of the editable install's finder.
    env["PYTHONPATH"] = str(site)
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("ok ")
