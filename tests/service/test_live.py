"""A real uvicorn on loopback: plans over HTTP, and the batch client end to end."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from perception.io import write_labels, write_scan
from service.client import ClientConfig, find_frames, retry_delay, run_client
from tests.service.conftest import tiny_scan


def test_plan_over_http(live_server: str, lidar_files) -> None:
    with httpx.Client(base_url=live_server, timeout=30) as http:
        assert http.get("/healthz").json() == {"status": "alive"}
        r = http.post("/plan", files=lidar_files, data={"goal": "40,0", "unknown": "free"})
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "ok" and r.json()["path"]["length_m"] >= 39.8
        r = http.post("/plan", files={"scan": lidar_files["scan"]}, data={"goal": "40,0"})
        assert r.status_code == 422 and r.json()["error"]["field"] == "labels"


def _flat_scans(folder: Path, n: int) -> None:
    points, labels = tiny_scan()
    for i in range(n):
        write_scan(folder / f"{i:06d}.bin", points)
        write_labels(folder / f"{i:06d}.label", labels)


def test_batch_client_writes_resumes_and_reports(live_server: str, tmp_path: Path) -> None:
    src, out = tmp_path / "frames", tmp_path / "out"
    _flat_scans(src, 3)
    frames = find_frames(src)
    assert [f.name for f in frames] == ["000000", "000001", "000002"]
    cfg = ClientConfig(url=live_server, goal="40,0", unknown="free", concurrency=2, timeout_s=30)
    results = run_client(frames, cfg, out)
    assert all(r.ok and not r.skipped for r in results), [r.error for r in results]
    for f in frames:
        body = json.loads((out / f"{f.name}.json").read_text())
        assert body["status"] == "ok" and "panel_png" not in body
        panel = cv2.imread(str(out / f"{f.name}.png"))
        assert panel is not None and panel.shape[1] > 3 * 256
    page = (out / "index.html").read_text()
    assert all(f'src="{f.name}.png"' in page for f in frames)
    # A rerun skips what is done and redoes a frame whose output went missing.
    (out / "000001.png").unlink()
    again = run_client(frames, cfg, out)
    assert [r.skipped for r in again] == [True, False, True] and all(r.ok for r in again)


def test_batch_client_retries_503_and_honours_retry_after(live_server: str, tmp_path: Path) -> None:
    src, out = tmp_path / "frames", tmp_path / "out"
    _flat_scans(src, 1)
    calls: list[int] = []

    async def flaky(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        if len(calls) <= 2:
            return httpx.Response(503, headers={"Retry-After": "0"},
                                  json={"error": {"status": 503, "field": None, "reason": "busy"}})
        async with httpx.AsyncClient(timeout=30) as forward:
            resp = await forward.send(
                httpx.Request(request.method, request.url, headers=request.headers,
                              content=request.content)
            )
            await resp.aread()
        return httpx.Response(resp.status_code, headers=resp.headers, content=resp.content)

    cfg = ClientConfig(url=live_server, goal="40,0", unknown="free", retries=3, timeout_s=30)
    results = run_client(find_frames(src), cfg, out, transport=httpx.MockTransport(flaky))
    assert results[0].ok and results[0].attempts == 3 and len(calls) == 3
    # Out of retries: the frame is reported, not written.
    cfg_no = ClientConfig(url=live_server, goal="40,0", unknown="free", retries=1)
    always_busy = httpx.MockTransport(lambda r: httpx.Response(503, headers={"Retry-After": "0"}))
    res = run_client(find_frames(src), cfg_no, tmp_path / "out2", transport=always_busy)
    assert not res[0].ok and res[0].error.startswith("503") and res[0].attempts == 2
    assert not (tmp_path / "out2" / "000000.json").exists()
    assert "503" in (tmp_path / "out2" / "index.html").read_text()
    # A 503 that names a field is not transient: no retry.
    calls.clear()

    def missing_model(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        body = {"error": {"status": 503, "field": "unknown", "reason": "no model"}}
        return httpx.Response(503, json=body)

    res = run_client(find_frames(src), cfg, tmp_path / "out3",
                     transport=httpx.MockTransport(missing_model))  # fmt: skip
    assert not res[0].ok and res[0].attempts == 1 and len(calls) == 1


def test_retry_delay_prefers_retry_after() -> None:
    cfg = ClientConfig(url="http://x", backoff_s=1.0, max_backoff_s=8.0)
    assert retry_delay(1, "2", cfg) == 2.0
    assert retry_delay(1, "999", cfg) == 8.0
    for attempt in range(1, 8):
        d = retry_delay(attempt, None, cfg)
        assert 0.5 * min(2 ** (attempt - 1), 8.0) <= d <= min(2 ** (attempt - 1), 8.0)


def test_find_frames_layouts(tmp_path: Path) -> None:
    kitti = tmp_path / "seq"
    for sub in ("image_2", "image_3"):
        (kitti / sub).mkdir(parents=True)
        for i in range(2):
            cv2.imwrite(str(kitti / sub / f"{i:06d}.png"), np.zeros((4, 4, 3), np.uint8))
    (kitti / "calib.txt").write_text("x")
    (kitti / "velodyne").mkdir()
    (kitti / "labels").mkdir()
    _flat_scans(kitti / "velodyne", 1)
    (kitti / "velodyne" / "000000.label").rename(kitti / "labels" / "000000.label")
    stereo = find_frames(kitti)
    assert [f.kind for f in stereo] == ["stereo", "stereo"]
    assert set(stereo[0].files) == {"left", "right", "calib"}
    lidar = find_frames(kitti, "lidar")
    assert [f.name for f in lidar] == ["000000"] and set(lidar[0].files) == {"scan", "labels", "calib"}
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in ("a_left.png", "a_right.jpg", "a_labels.png", "b_left.png"):
        (flat / name).write_bytes(b"")
    frames = find_frames(flat)
    assert [f.name for f in frames] == ["a"] and set(frames[0].files) == {"left", "right", "labels"}
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no frames"):
        find_frames(empty)
