"""`imagine serve --stereo psmnet`: PSMNet as the disparity backend of the service."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from fastapi.testclient import TestClient

from perception.stereo.psmnet import PSMNet
from service.app import create_app
from service.cli import main
from service.settings import ServiceSettings
from tests.service.conftest import png_bytes, stereo_pair, wait_ready


def _files() -> dict:
    left, right = stereo_pair()
    labels = np.full(left.shape[:2], 50, np.uint8)  # building
    return {"left": ("l.png", png_bytes(left), "image/png"),
            "right": ("r.png", png_bytes(right), "image/png"),
            "labels": ("x.png", png_bytes(labels), "image/png")}


def test_missing_psmnet_checkpoint_is_a_503_naming_the_file(tiny_weights, tmp_path) -> None:
    missing = tmp_path / "psmnet_kitti.tar"
    settings = ServiceSettings(weights=tiny_weights, segmenter=False, stereo="psmnet",
                               psmnet=missing)
    with TestClient(create_app(settings)) as c:
        wait_ready(c)
        stereo = c.get("/readyz").json()["models"]["stereo"]
        assert stereo["loaded"] is False and stereo["name"] == "psmnet"
        assert "psmnet_kitti.tar" in stereo["error"]
        r = c.post("/plan", files=_files(), data={"goal": "10,0"})
        assert r.status_code == 503
        err = r.json()["error"]
        assert err["field"] == "left" and "psmnet_kitti.tar" in err["reason"]
        assert c.get("/version").json()["models"]["stereo"]["name"] == "psmnet"


def test_psmnet_backend_plans_a_stereo_request(tiny_weights, tmp_path) -> None:
    torch.manual_seed(0)
    model = PSMNet(maxdisp=16, align_corners=True).eval()
    ckpt = tmp_path / "psmnet.tar"
    torch.save({"state_dict": {f"module.{k}": v for k, v in model.state_dict().items()}}, ckpt)
    settings = ServiceSettings(weights=tiny_weights, segmenter=False, stereo="psmnet",
                               psmnet=ckpt, psmnet_maxdisp=16, request_timeout_s=120)
    with TestClient(create_app(settings)) as c:
        wait_ready(c)
        assert c.get("/readyz").json()["models"]["stereo"] == {
            "loaded": True, "name": "psmnet", "version": "psmnet.tar", "error": None}
        r = c.post("/plan", files=_files(), data={"goal": "5,0", "unknown": "free"})
        assert r.status_code == 200, r.text
        assert "stereo" in r.json()["timings_ms"]


def test_serve_refuses_psmnet_without_the_backend(tmp_path: Path, capsys) -> None:
    rc = main(["serve", "--psmnet", str(tmp_path / "x.tar")])
    assert rc == 2 and "--stereo psmnet" in capsys.readouterr().err
