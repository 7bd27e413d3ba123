"""Shared fixtures: a tiny random-weight inpainting checkpoint, one app per session, tiny inputs.

The inputs are built in code on the service's default calibration so their geometry is known:
a flat road seen by the lidar from 6 to 45 m ahead, and a building wall at x = 25 m on the
left (y 1..6 m). Stereo: a random-texture frontal plane 16 px of disparity away, all labelled
building.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import uvicorn
from fastapi.testclient import TestClient

from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.model import InpaintNet
from service.app import create_app
from service.request import default_calib
from service.settings import ServiceSettings

WALL_X = 25.0
WALL_Y = (1.0, 6.0)
GROUND_Z = -1.73
STEREO_DISPARITY = 16


def png_bytes(img: np.ndarray) -> bytes:
    """RGB (H, W, 3) or grey (H, W) array -> PNG bytes."""
    arr = img[:, :, ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    assert ok
    return buf.tobytes()


def tiny_scan() -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) float32 points and (N,) uint32 raw labels: road ground + a building wall."""
    # One point per 0.2 m cell centre, so every ground cell in view is observed.
    xs, ys = np.meshgrid(np.arange(6.1, 45.0, 0.2), np.arange(-7.9, 8.0, 0.2))
    ground = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, GROUND_Z)])
    wy, wz = np.meshgrid(np.arange(WALL_Y[0], WALL_Y[1], 0.1), np.arange(GROUND_Z, 0.5, 0.2))
    wall = np.column_stack([np.full(wy.size, WALL_X + 0.05), wy.ravel(), wz.ravel()])
    xyz = np.concatenate([ground, wall])
    points = np.column_stack([xyz, np.full(len(xyz), 0.5)]).astype(np.float32)
    labels = np.concatenate([np.full(len(ground), 40), np.full(len(wall), 50)]).astype(np.uint32)
    return points, labels


def stereo_pair(width: int = 320, height: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """A random-texture frontal plane: right = left shifted by STEREO_DISPARITY px."""
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (height, width + STEREO_DISPARITY), dtype=np.uint8)
    tex = cv2.GaussianBlur(tex, (3, 3), 0)
    # A point at left column u appears at right column u - d.
    left = tex[:, :width]
    right = tex[:, STEREO_DISPARITY:]
    return np.dstack([left] * 3), np.dstack([right] * 3)


def write_tiny_weights(path: Path) -> Path:
    """A random-weight export written through the inpainting package's own API."""
    torch.manual_seed(0)
    config = InpaintConfig(width=4, refine_width=4)
    save_export(path, InpaintNet(config), config, {"pool_factor": 2, "name": "tiny-random"})
    return path


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_weights(tmp_path_factory.mktemp("weights") / "tiny_inpaint.pt")


def wait_ready(client: TestClient, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.05)
    raise AssertionError(f"service not ready after {timeout_s} s: {client.get('/readyz').json()}")


@pytest.fixture(scope="session")
def settings(tiny_weights: Path) -> ServiceSettings:
    # No segmentation model (not even the shipped one): tests of images without labels say so.
    return ServiceSettings(
        weights=tiny_weights, require_weights=True, segmenter=False, workers=2, queue=4,
        max_upload_mb=2.0,
    )


@pytest.fixture(scope="session")
def client(settings: ServiceSettings) -> Iterator[TestClient]:
    """One started, ready app for the whole session (models load once)."""
    with TestClient(create_app(settings)) as c:
        wait_ready(c)
        yield c


@pytest.fixture(scope="session")
def lidar_files() -> dict[str, tuple[str, bytes, str]]:
    points, labels = tiny_scan()
    return {
        "scan": ("000000.bin", points.tobytes(), "application/octet-stream"),
        "labels": ("000000.label", labels.tobytes(), "application/octet-stream"),
    }


@pytest.fixture(scope="session")
def calib_text() -> str:
    from perception.io import format_calib_text

    return format_calib_text(default_calib())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def live_server(settings: ServiceSettings) -> Iterator[str]:
    """A real uvicorn on 127.0.0.1 (a free port) in a thread; always shut down."""
    port = free_port()
    config = uvicorn.Config(
        create_app(settings), host="127.0.0.1", port=port, log_level="warning", lifespan="on"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        import httpx

        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or not thread.is_alive():
                raise AssertionError("uvicorn did not become ready")
            time.sleep(0.1)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=15)
