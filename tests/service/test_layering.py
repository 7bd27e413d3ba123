"""The library/service split: the pipeline raises domain errors and knows no HTTP; the service
alone maps them to statuses, and no library ValueError becomes a 500."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from fastapi.testclient import TestClient

from perception.errors import InputError, ModelUnavailable, UnsupportedInput
from perception.io.decode import check_image_header, decode_scan
from planning.pipeline import BevInput, Models, PlanQuery, UnknownMode, plan
from service import request as request_module
from service.app import create_app
from tests.service.conftest import wait_ready


def test_library_imports_no_service_and_no_web_framework() -> None:
    code = (
        "import sys, planning.pipeline, perception.io.decode, perception.errors\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('service', 'fastapi', 'starlette'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_pipeline_raises_domain_errors_without_http_statuses() -> None:
    bev = BevInput(np.full((256, 256), 9, np.uint8), np.zeros((256, 256), bool))
    with pytest.raises(InputError) as err:
        plan(bev, PlanQuery(goal=(99.0, 0.0), unknown=UnknownMode.FREE), Models())
    assert err.value.field == "goal" and "outside the grid" in err.value.reason
    assert not hasattr(err.value, "status")
    with pytest.raises(ModelUnavailable) as missing:
        plan(bev, PlanQuery(goal=(20.0, 0.0)), Models(inpainter_error="no weights"))
    assert missing.value.field == "unknown" and "no weights" in missing.value.reason
    # Defaults: the standard grid and a fresh timer.
    out = plan(bev, PlanQuery(goal=(20.0, 0.0), unknown=UnknownMode.FREE), Models())
    assert out.path is not None and "plan" in out.timings_ms


def test_decoders_name_the_input_and_tell_unsupported_from_broken() -> None:
    with pytest.raises(UnsupportedInput) as gif:
        check_image_header(b"GIF89a" + bytes(20), "left")
    assert gif.value.field == "left"
    with pytest.raises(InputError) as broken:
        decode_scan(bytes(15), "scan")
    assert type(broken.value) is InputError and "multiple of 16" in broken.value.reason


@pytest.mark.parametrize(
    ("exc", "status", "field"),
    [
        (InputError("goal", "lies in a wall"), 422, "goal"),
        (UnsupportedInput("left", "WEBP is not supported"), 415, "left"),
        (ModelUnavailable("left", "stereo is off"), 503, "left"),
        (ValueError("operands could not be broadcast"), 422, None),
    ],
)
def test_service_maps_library_errors(settings, lidar_files, monkeypatch, exc, status, field) -> None:
    def failing_plan(*args, **kwargs):
        raise exc

    monkeypatch.setattr(request_module, "plan", failing_plan)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        wait_ready(c)
        r = c.post("/plan", files=lidar_files, data={"goal": "40,0", "unknown": "free"})
    err = r.json()["error"]
    assert (r.status_code, err["status"], err["field"]) == (status, status, field)
    assert str(exc.args[0]).split(":")[-1].strip() in err["reason"]
