"""The service as a user starts it: the shipped weights (inpainter, segmenter)
on the shipped samples."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import ServiceSettings
from tests.service.conftest import wait_ready

SAMPLES = Path(__file__).resolve().parents[2] / "service" / "samples"
WEIGHTS = Path(__file__).resolve().parents[2] / "weights"


@pytest.fixture(scope="module")
def shipped() -> Iterator[TestClient]:
    if not (WEIGHTS / "inpaint.pt").is_file() or not (WEIGHTS / "segmenter.pt").is_file():
        pytest.fail("the shipped weights are missing from weights/")
    with TestClient(create_app(ServiceSettings())) as c:
        wait_ready(c, timeout_s=180)
        yield c


def _file(name: str) -> tuple[str, bytes]:
    return name, (SAMPLES / name).read_bytes()


def test_shipped_models_load_and_report(shipped: TestClient) -> None:
    models = shipped.get("/readyz").json()["models"]
    assert models["inpainter"]["loaded"] and models["segmenter"]["loaded"]
    assert models["stereo"] == {"loaded": True, "name": "sgbm", "version": None, "error": None}
    inpainter = shipped.app.state.runtime.models.inpainter
    # The default ships without a calibration file: the planning study chose its raw
    # probabilities (weights/MODEL_CARD.md).
    assert inpainter.calibration is None and inpainter.config.arch == "unet"


def test_shipped_samples_plan(shipped: TestClient) -> None:
    lidar = shipped.post("/plan", files={"scan": _file("scan.bin"), "labels": _file("scan.label")},
                         data={"goal": "30,0"})
    assert lidar.status_code == 200 and lidar.json()["status"] == "ok", lidar.text
    assert lidar.json()["planner"]["imagined"] == "cost"
    stereo = {"left": _file("left.png"), "right": _file("right.png"), "calib": _file("calib.txt")}
    labelled = shipped.post("/plan", files={**stereo, "labels": _file("left_labels.png")},
                            data={"goal": "25,0"})
    assert labelled.status_code == 200 and labelled.json()["status"] == "ok", labelled.text
    # Without labels: the shipped segmenter, and the ground model overruling it.
    segmented = shipped.post("/plan", files=stereo, data={"goal": "25,0"})
    body = segmented.json()
    assert segmented.status_code == 200 and body["status"] == "ok", segmented.text
    assert body["timings_ms"]["segmentation"] > 0
    # Stereo: cells labelled obstacle with only ground-height points are left unknown.
    note = next(n for n in body["notes"] if n.startswith("labels and geometry disagreed"))
    assert "(now unknown, left to the inpainting network)" in note
    bev = shipped.post("/plan", files={"bev": _file("bev.png")}, data={"goal": "30,0",
                                                                       "format": "png"})
    assert bev.status_code == 200 and bev.headers["content-type"] == "image/png"
