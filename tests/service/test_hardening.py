"""Hardening: each input that used to break the service is now a named 4xx (or a note), the
deadline frees the worker, and uploads are bounded before the queue."""

from __future__ import annotations

import asyncio
import time
import tracemalloc

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from perception.errors import InputError
from perception.io.decode import LabelsFormat, decode_label_image
from perception.labels import CITYSCAPES_RGB, rgb_to_train
from planning import pipeline as plan_module
from planning.pipeline import BevInput, Models, PlanQuery, Timer, UnknownMode, plan
from service.app import InflightLimit, create_app
from service.request import default_calib
from service.settings import ServiceSettings
from tests.service.conftest import (
    WALL_X,
    png_bytes,
    stereo_pair,
    tiny_scan,
    wait_ready,
)


def error_of(resp) -> tuple[int, str | None, str]:
    err = resp.json()["error"]
    assert err["status"] == resp.status_code
    return resp.status_code, err["field"], err["reason"]


def _calib_with(**change) -> bytes:
    c = default_calib()
    d = {k: np.array(getattr(c, k)) for k in ("P0", "P1", "P2", "P3", "Tr")}
    for k, v in change.items():
        if callable(v):
            v(d)
        else:
            d[k] = v
    lines = [f"{k}: " + " ".join(f"{x:.12e}" for x in d[k].ravel()) for k in d if d[k] is not None]
    return ("\n".join(lines) + "\n").encode()


def _stereo_files(w: int = 320, h: int = 96, labels: bool = True, calib: bytes | None = None):
    left, right = stereo_pair(w, h) if w >= 32 else (
        np.full((h, w, 3), 128, np.uint8), np.full((h, w, 3), 128, np.uint8))
    files = {"left": ("l.png", png_bytes(left), "image/png"),
             "right": ("r.png", png_bytes(right), "image/png")}
    if labels:
        files["labels"] = ("lab.png", png_bytes(np.full((h, w), 50, np.uint8)), "image/png")
    if calib is not None:
        files["calib"] = ("calib.txt", calib, "text/plain")
    return files


# -- 1. tiny images -------------------------------------------------------------------------


@pytest.mark.parametrize("labels", [True, False])
def test_tiny_images_are_a_named_422(client: TestClient, labels: bool) -> None:
    r = client.post("/plan", files=_stereo_files(8, 8, labels=labels), data={"goal": "10,0"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "left") and "at least 16 px" in reason


# -- 2. degenerate calibration ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"Tr": np.zeros((3, 4))}, "not a rotation"),
        ({"P2": lambda d: d.update(P2=d["P3"].copy(), P3=d["P2"].copy())}, "swapped"),
        ({"P2": lambda d: d["P2"].__setitem__((0, 0), 0.0)}, "positive focal"),
        ({"P2": lambda d: d["P2"].__setitem__((2, 2), 0.0)}, "singular"),
        ({"P3": lambda d: d["P3"].__setitem__((0, 3), 1e308)}, "beyond 1e7"),
    ],
)
def test_degenerate_calibration_is_a_422_naming_the_key(client, lidar_files, change, needle):
    calib = _calib_with(**change)
    r = client.post("/plan", files=_stereo_files(calib=calib), data={"goal": "10,0"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "calib") and needle in reason, reason
    if "Tr" in change:  # the scan path refused it silently before (every cell unknown)
        files = {**lidar_files, "calib": ("calib.txt", calib, "text/plain")}
        code, field, reason = error_of(client.post("/plan", files=files, data={"goal": "30,0"}))
        assert (code, field) == (422, "calib") and needle in reason


def test_calibration_without_tr_serves_stereo_and_refuses_scans(client, lidar_files) -> None:
    no_tr = _calib_with(Tr=None)
    r = client.post("/plan", files=_stereo_files(calib=no_tr),
                    data={"goal": "5,0", "unknown": "free"})
    assert r.status_code == 200, r.text
    assert any("no velodyne -> camera transform" in n for n in r.json()["notes"])
    files = {**lidar_files, "calib": ("calib.txt", no_tr, "text/plain")}
    code, field, reason = error_of(client.post("/plan", files=files, data={"goal": "30,0"}))
    assert (code, field) == (422, "calib") and "scan needs it" in reason


def test_object_format_calibration_applies_r0_rect(client) -> None:
    c = default_calib()
    a = np.deg2rad(0.75)
    r0 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    text = "".join(
        f"P{i}: " + " ".join(f"{x:.12e}" for x in c.P(i).ravel()) + "\n" for i in range(4)
    ) + "R0_rect: " + " ".join(f"{x:.12e}" for x in r0.ravel()) + "\n" + (
        "Tr_velo_to_cam: " + " ".join(f"{x:.12e}" for x in (r0.T @ c.Tr).ravel()) + "\n")
    r = client.post("/plan", files=_stereo_files(calib=text.encode()),
                    data={"goal": "5,0", "unknown": "free"})
    assert r.status_code == 200, r.text
    tr = np.array(r.json()["calib"]["Tr"])
    assert np.allclose(tr, c.Tr, atol=1e-9)


# -- 3. the pixel limit cannot be bypassed --------------------------------------------------


def test_jpeg_fill_byte_does_not_bypass_the_pixel_limit(client) -> None:
    ok, buf = cv2.imencode(".jpg", np.zeros((10000, 10000), np.uint8))
    assert ok
    data = buf.tobytes()
    data = data[:2] + b"\xff" + data[2:]  # a legal fill byte before the first marker
    small = png_bytes(np.zeros((96, 320, 3), np.uint8))
    t0 = time.perf_counter()
    r = client.post("/plan", files={"left": ("l.jpg", data, "image/jpeg"),
                                    "right": ("r.png", small, "image/png")},
                    data={"goal": "10,0"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "left") and "10000x10000" in reason
    assert time.perf_counter() - t0 < 2.0  # refused from the header, never decoded


def test_stereo_images_are_bounded_below_the_global_limit(tiny_weights) -> None:
    settings = ServiceSettings(weights=tiny_weights, segmenter=False, max_stereo_mpx=0.02)
    with TestClient(create_app(settings)) as c:
        wait_ready(c)
        r = c.post("/plan", files=_stereo_files(320, 96), data={"goal": "10,0"})
        code, field, reason = error_of(r)
        assert (code, field) == (422, "left") and "0.02 Mpx" in reason


# -- 4. colour labels in O(pixels) memory ---------------------------------------------------


def test_colour_labels_of_many_distinct_colours_decode_in_bounded_memory() -> None:
    h, w = 1024, 1024
    idx = np.arange(h * w, dtype=np.int64)
    rgb = np.stack([(idx >> 16) & 255, (idx >> 8) & 255, idx & 255], -1).astype(np.uint8)
    rgb = rgb.reshape(h, w, 3)
    rgb[:8, :8] = CITYSCAPES_RGB[0]  # some real road pixels
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok
    decode_label_image(buf.tobytes(), "labels", LabelsFormat.CITYSCAPES_RGB)  # build the LUT
    tracemalloc.start()
    out = decode_label_image(buf.tobytes(), "labels", LabelsFormat.CITYSCAPES_RGB)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert (out[:8, :8] == 9).all()  # road
    # ~1 M distinct colours: the old per-colour table needed ~1 GB; now a few bytes a pixel.
    assert peak < 40 * h * w, peak
    kitti = decode_label_image(buf.tobytes(), "labels", LabelsFormat.KITTI_RGB)
    sample = rgb[::37, ::41]
    assert np.array_equal(kitti[::37, ::41], rgb_to_train(sample))


# -- 5. deadline ----------------------------------------------------------------------------


def test_deadline_answers_504_and_frees_the_worker(tiny_weights, lidar_files, monkeypatch):
    settings = ServiceSettings(weights=tiny_weights, segmenter=False, workers=1, queue=2,
                               request_timeout_s=0.5)
    real = plan_module.build_bev

    def slow(inp, models, grid, timer, notes=None):
        if isinstance(inp, BevInput):
            time.sleep(1.0)  # a stage that overruns the deadline
        return real(inp, models, grid, timer, notes)

    monkeypatch.setattr(plan_module, "build_bev", slow)
    from tests.service.test_app import _bev_png

    with TestClient(create_app(settings)) as c:
        wait_ready(c)
        t0 = time.perf_counter()
        r = c.post("/plan", files={"bev": ("b.png", _bev_png(), "image/png")},
                   data={"goal": "40,0"})
        code, field, reason = error_of(r)
        assert code == 504 and "deadline" in reason
        assert time.perf_counter() - t0 < 0.9  # answered at the deadline, not after the stage
        time.sleep(0.7)  # the abandoned job stops at its next stage boundary
        r = c.post("/plan", files=lidar_files, data={"goal": "30,0"})
        assert r.status_code == 200, r.text
        assert c.get("/readyz").status_code == 200


def test_timer_refuses_to_start_a_stage_after_the_deadline() -> None:
    t = Timer(deadline=time.monotonic() - 1)
    with pytest.raises(plan_module.DeadlineExceeded, match="inpaint"), t("inpaint"):
        pass


# -- 6. silent garbage becomes notes --------------------------------------------------------


def test_learning_id_labels_are_detected_and_noted(client, lidar_files) -> None:
    points, _ = tiny_scan()
    learning = np.full(len(points), 9, np.uint32)  # "road" as a learning id
    files = {"scan": lidar_files["scan"], "labels": ("s.label", learning.tobytes())}
    r = client.post("/plan", files=files, data={"goal": "30,0", "unknown": "free"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert any("learning ids" in n for n in body["notes"])
    assert body["observed_share"] is not None and body["observed_share"] > 0.3


def test_a_scan_of_50_points_says_almost_nothing_was_observed(client) -> None:
    points, labels = tiny_scan()
    files = {"scan": ("s.bin", points[:50].tobytes()), "labels": ("s.label", labels[:50].tobytes())}
    r = client.post("/plan", files=files, data={"goal": "7,0"})
    assert r.status_code == 200, r.text
    notes = r.json()["notes"]
    assert any("almost nothing was observed" in n for n in notes), notes


def test_mostly_imagined_maps_are_noted() -> None:
    classes = np.zeros((256, 256), np.uint8)
    mask = np.zeros_like(classes, bool)
    mask[50:200, 0:200] = True  # 30,000 cells to inpaint
    classes[120:130, 0:100] = 9  # 1,000 observed
    mask[classes > 0] = False
    share, notes = plan_module.input_notes(classes, mask)
    assert share == pytest.approx(1000 / 30000)
    assert any("mostly imagined: 97 %" in n for n in notes) and len(notes) == 1
    classes[50:200, 0:200] = 9  # everything observed: no note
    assert plan_module.input_notes(classes, np.zeros_like(mask)) == (1.0, [])


def test_goal_on_an_observed_obstacle_is_refused_before_inpainting() -> None:
    class Exploding:
        name, version, calibration = "x", "x", None

        def __call__(self, classes, mask):
            raise AssertionError("the inpainter must not run for a refused goal")

    classes = np.full((256, 256), 9, np.uint8)
    classes[100:110, 100:110] = 13
    from perception.grid import DEFAULT_GRID as G

    x, y = G.cell_to_xy(np.array(105), np.array(105))
    with pytest.raises(InputError) as err:
        plan(BevInput(classes, np.zeros_like(classes, bool)),
             PlanQuery(goal=(float(x), float(y)), unknown=UnknownMode.INPAINT),
             Models(inpainter=Exploding(), inpainter_error=None), G, Timer())
    assert err.value.field == "goal"
    assert "observed obstacle (building)" in err.value.reason


# -- 7. bounds before the queue and a strict schema -------------------------------------------


def test_inflight_limit_refuses_before_reading_the_body() -> None:
    gate = asyncio.Event()
    read: list[int] = []

    async def app(scope, receive, send):
        read.append(1)
        await gate.wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    mw = InflightLimit(app, limit=1, retry_after_s=3)
    sent: list[dict] = []

    async def send(message):
        sent.append(message)

    async def receive():
        raise AssertionError("the refused request's body must not be read")

    scope = {"type": "http", "path": "/plan", "method": "POST", "headers": []}

    async def main() -> None:
        first = asyncio.create_task(mw(scope, receive, send))
        await asyncio.sleep(0.01)
        await mw(scope, receive, send)  # the second one, while the first runs
        gate.set()
        await first

    asyncio.run(main())
    starts = [m for m in sent if m["type"] == "http.response.start"]
    assert [m["status"] for m in starts] == [503, 200]
    assert (b"retry-after", b"3") in starts[0]["headers"]
    assert read == [1] and mw.active == 0


def test_openapi_describes_the_goal_format(client) -> None:
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/plan"]["post"]["requestBody"]["content"]["multipart/form-data"]
    ref = body["schema"]["$ref"].split("/")[-1]
    props = schema["components"]["schemas"][ref]
    assert "goal" in props["required"] and "pattern" in props["properties"]["goal"]
    assert "504" in schema["paths"]["/plan"]["post"]["responses"]
    r = client.post("/plan", files={"bev": ("b.png", b"x", "image/png")}, data={"goal": "1;2"})
    code, field, _ = error_of(r)
    assert (code, field) == (422, "goal")


def test_wall_goal_constant_is_still_an_obstacle_goal(client, lidar_files) -> None:
    # The README's lidar request still plans; a goal in the wall is still refused (early now).
    r = client.post("/plan", files=lidar_files, data={"goal": f"{WALL_X + 0.1},3.5"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "goal") and "observed obstacle" in reason
