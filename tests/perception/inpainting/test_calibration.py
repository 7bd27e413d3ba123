import json
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.inpainting.calibration import (
    Calibration,
    fit_isotonic,
    fit_platt,
    reliability,
    sidecar_path,
)
from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.infer import Inpainter
from perception.inpainting.model import InpaintNet
from service.cli import main

from .conftest import make_pair, write_pairs


def _overconfident(n: int = 200_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes drawn with probability q, reported as p = q**0.3 (far too sure of obstacles)."""
    rng = np.random.default_rng(seed)
    q = rng.random(n)
    y = rng.random(n) < q
    return q**0.3, y


def test_reliability_and_ece() -> None:
    p = np.array([0.05, 0.05, 0.95, 0.95])
    y = np.array([False, False, True, True])
    rel = reliability(p, y, bins=10)
    assert rel["ece"] == pytest.approx(0.05) and rel["n"] == 4
    assert rel["bins"][0]["count"] == 2 and rel["bins"][5]["count"] == 0
    assert rel["bins"][5]["mean_p"] is None


@pytest.mark.parametrize("fit", [fit_platt, fit_isotonic])
def test_fits_lower_the_ece_of_an_overconfident_model(fit) -> None:
    p, y = _overconfident()
    cal = fit(p, y)
    ptest, ytest = _overconfident(seed=1)
    before = reliability(ptest, ytest)["ece"]
    after = reliability(cal.apply(ptest), ytest)["ece"]
    assert before > 0.1 and after < before / 3
    # Monotone: the order of cells is kept.
    grid = np.linspace(0, 1, 101, dtype=np.float32)
    assert np.all(np.diff(cal.apply(grid)) >= -1e-6)
    assert np.isnan(cal.apply(np.array([np.nan], np.float32))).all()
    # It survives its own serialisation.
    again = Calibration.from_meta({"calibration": cal.to_dict()})
    assert np.allclose(again.apply(grid), cal.apply(grid), atol=1e-5)


def test_bad_calibrations_are_refused() -> None:
    with pytest.raises(ValueError):
        Calibration(a=0.0)
    with pytest.raises(ValueError):
        Calibration(method="isotonic", xs=(0.0, 1.0), ys=(0.8, 0.2))
    with pytest.raises(ValueError, match="unknown calibration"):
        Calibration.from_meta({"calibration": {"method": "magic"}})
    with pytest.raises(ValueError, match="both"):
        fit_platt(np.array([0.2, 0.3]), np.array([True, True]))


def test_calibrate_cli_writes_a_sidecar_that_load_applies(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    cfg = InpaintConfig(width=4)
    weights = tmp_path / "inpaint.pt"
    save_export(weights, InpaintNet(cfg), cfg, {"pool_factor": 2, "name": "tiny"})
    pairs = tmp_path / "pairs"
    write_pairs(pairs, {"13": 3, "10": 2}, size=32)
    rc = main(["calibrate", "--weights", str(weights), "--data", str(pairs), "--sequences", "13",
               "--eval", f"lidar={pairs}:10", "--report", str(tmp_path / "rep"),
               "--no-progress", "--target", "world"])
    assert rc == 0, capsys.readouterr().err
    side = sidecar_path(weights)
    doc = json.loads(side.read_text())
    assert doc["fitted_on"] == ["13"] and doc["calibration"]["method"] == "isotonic"
    assert (tmp_path / "rep" / "reliability_lidar.png").is_file()
    rel = json.loads((tmp_path / "rep" / "reliability.json").read_text())
    assert set(rel["eval"]["lidar"]) >= {"raw", "calibrated"}
    inp = Inpainter.load(weights)
    assert inp.calibration is not None
    raw = Inpainter.load(weights)
    raw.calibration = None
    pair = make_pair(32, np.random.default_rng(3))
    a = inp(pair["input"], pair["mask"])
    b = raw(pair["input"], pair["mask"])
    hole = pair["mask"] & (pair["input"] == 0)
    assert np.array_equal(a.classes, b.classes)  # calibration never changes the fill
    assert np.allclose(a.obstacle_prob[hole], inp.calibration.apply(b.obstacle_prob[hole]))
    assert np.array_equal(a.obstacle_prob[~hole], b.obstacle_prob[~hole], equal_nan=True)
    # The test sequence is never a calibration sequence.
    assert main(["calibrate", "--weights", str(weights), "--data", str(pairs), "--sequences",
                 "10", "--out", str(tmp_path / "x.json")]) == 2
    # A calibration fitted for other weights is refused with the file named.
    doc["weights_version"] = "000000000000"
    side.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="calibration.json"):
        Inpainter.load(weights)
