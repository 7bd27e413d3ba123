"""TestClient tests of every route and of the bad inputs ``POST /plan`` must refuse."""

from __future__ import annotations

import base64
import threading
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from perception.bev import hull_mask
from perception.grid import DEFAULT_GRID
from perception.io import format_calib_text
from perception.render import render_bev
from perception.synth.stereo import StereoConfig, kitti_calib
from service.app import create_app
from service.routes import plan as plan_routes
from service.settings import ServiceSettings
from tests.service.conftest import (
    STEREO_DISPARITY,
    WALL_X,
    WALL_Y,
    png_bytes,
    stereo_pair,
    tiny_scan,
    wait_ready,
)

G = DEFAULT_GRID


def decode_layer(layer: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(layer["data"]), layer["dtype"]).reshape(layer["shape"])


def ros_data(body: dict) -> np.ndarray:
    info = body["occupancy"]["info"]
    return np.array(body["occupancy"]["data"], np.int8).reshape(info["height"], info["width"])


def ros_cell_of(x: float, y: float) -> tuple[int, int]:
    """Metres -> (row, col) in the response's ROS order, as a ROS consumer computes it:
    row = floor((y - y_min) / res), col = floor((x - x_min) / res)."""
    row = int(np.floor((y - G.y_min) / G.resolution))
    return row, int(np.floor((x - G.x_min) / G.resolution))


def error_of(resp) -> tuple[int, str | None, str]:
    err = resp.json()["error"]
    assert err["status"] == resp.status_code
    return resp.status_code, err["field"], err["reason"]


# -- ops routes --------------------------------------------------------------------------------


def test_healthz(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "alive"}


def test_readyz_and_version_report_the_loaded_model(client: TestClient) -> None:
    r = client.get("/readyz")
    assert r.status_code == 200
    models = r.json()["models"]
    assert models["inpainter"]["loaded"] and models["inpainter"]["name"] == "tiny-random"
    v = client.get("/version").json()
    assert v["api"] == "1" and v["torch"].startswith("2.13")
    assert v["models"]["inpainter"]["version"] == models["inpainter"]["version"]


def test_readyz_is_503_until_started() -> None:
    # Without the lifespan (no `with`), the models never load.
    c = TestClient(create_app(ServiceSettings(warmup=False)))
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["status"] == "loading"
    assert c.get("/healthz").status_code == 200


def test_corrupt_weights_fail_readiness_and_plans(tmp_path, lidar_files) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with TestClient(create_app(ServiceSettings(weights=bad, require_weights=True))) as c:
        deadline = time.monotonic() + 30
        while c.get("/readyz").json()["status"] == "loading" and time.monotonic() < deadline:
            time.sleep(0.05)
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "failed"
        assert "bad.pt" in r.json()["reason"]
        r = c.post("/plan", files=lidar_files, data={"goal": "30,0"})
        assert r.status_code == 503 and "bad.pt" in r.json()["error"]["reason"]


def test_missing_default_weights_refuses_inpaint_only(tmp_path, lidar_files, monkeypatch) -> None:
    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(tmp_path))  # no inpaint.pt there
    with TestClient(create_app(ServiceSettings(warmup=False))) as c:
        wait_ready(c)
        assert c.get("/readyz").json()["models"]["inpainter"]["loaded"] is False
        r = c.post("/plan", files=lidar_files, data={"goal": "30,0"})
        assert error_of(r)[:2] == (503, "unknown")
        r = c.post("/plan", files=lidar_files, data={"goal": "30,0", "unknown": "free"})
        assert r.status_code == 200


def test_openapi_documents_plan(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/plan"]["post"]
    form = op["requestBody"]["content"]["multipart/form-data"]["schema"]
    props = spec["components"]["schemas"][form["$ref"].split("/")[-1]]["properties"]
    assert {"left", "right", "labels", "calib", "scan", "bev", "goal", "unknown"} <= set(props)
    assert {"400", "413", "415", "422", "503"} <= set(op["responses"])
    assert "image/png" in op["responses"]["200"]["content"]
    assert client.get("/docs").status_code == 200


# -- POST /plan: the three inputs ------------------------------------------------------------


def test_lidar_plan_json(client: TestClient, lidar_files) -> None:
    r = client.post("/plan", files=lidar_files, data={"goal": "40,0", "unknown": "free"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok" and body["input"] == "lidar"
    # The header carries the body's stage timings (what the metrics middleware reads).
    header = dict(item.split("=") for item in r.headers["x-timings-ms"].split(","))
    assert set(header) == set(body["timings_ms"]) and {"decode", "bev", "total"} <= set(header)
    assert float(header["total"]) == pytest.approx(body["timings_ms"]["total"], abs=0.06)
    info = body["occupancy"]["info"]
    assert (info["width"], info["height"], info["resolution"]) == (G.cols, G.rows, G.resolution)
    assert info["origin"]["position"] == {"x": G.x_min, "y": G.y_min, "z": 0.0}
    occ = ros_data(body)
    assert set(np.unique(occ)) <= {-1, 0, 100}
    # The wall: occupied where ROS indexing puts (x = 25, y = 3.5); road is free.
    assert occ[ros_cell_of(WALL_X + 0.1, sum(WALL_Y) / 2)] == 100
    assert occ[ros_cell_of(30.0, -3.0)] == 0
    assert occ[ros_cell_of(2.0, 20.0)] == -1  # outside the camera wedge: never seen
    path = body["path"]
    assert path["cells"][0] == list(ros_cell_of(0.0, 0.0))
    assert path["cells"][-1] == list(ros_cell_of(40.0, 0.0))
    steps = np.abs(np.diff(np.array(path["cells"]), axis=0))
    assert steps.max() == 1  # 8-connected
    expect = G.resolution * np.where(steps.sum(1) == 2, np.sqrt(2), 1).sum()
    assert path["length_m"] == pytest.approx(expect, abs=1e-3)
    assert path["length_m"] >= 40.0 - G.resolution
    assert all(occ[tuple(c)] != 100 for c in path["cells"])
    assert body["calib"]["source"].startswith("default")
    assert body["model"] is None and body["semantic"] is None
    assert {"decode", "bev", "plan", "total"} <= set(body["timings_ms"])


def test_lidar_plan_inpaint_layers(client: TestClient, lidar_files) -> None:
    r = client.post(
        "/plan", files=lidar_files, data={"goal": "40,0", "include": "semantic,probability"}
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"]["name"] == "tiny-random" and "inpaint" in body["timings_ms"]
    sem, sem_in = decode_layer(body["semantic"]), decode_layer(body["semantic_input"])
    prob = decode_layer(body["probability"])
    assert sem.shape == prob.shape == G.shape and sem.dtype == np.uint8
    assert prob.dtype == np.float32
    observed = sem_in > 0
    assert np.array_equal(sem[observed], sem_in[observed])  # observed cells kept
    assert (sem > 0).sum() > observed.sum()  # the hull got filled
    assert sem_in[ros_cell_of(WALL_X + 0.1, 3.5)] == 13  # building
    assert np.isnan(prob[sem == 0]).all() and not np.isnan(prob[sem > 0]).any()
    occ = ros_data(body)
    assert np.array_equal(occ == -1, sem == 0)


def test_unknown_policies_differ(client: TestClient, lidar_files) -> None:
    # A goal in unseen space: fine when unknown is free, an obstacle when it is occupied.
    data = {"goal": "45,20"}
    r = client.post("/plan", files=lidar_files, data={**data, "unknown": "free"})
    assert r.status_code == 200 and r.json()["status"] == "ok"
    r = client.post("/plan", files=lidar_files, data={**data, "unknown": "occupied"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "goal") and "unknown" in reason
    # Observed goal, pessimistic policy: the unseen gap in front of the car blocks every path.
    r = client.post("/plan", files=lidar_files, data={"goal": "40,0", "unknown": "occupied"})
    assert r.status_code == 200
    assert r.json()["status"] == "no_path" and r.json()["path"] is None
    assert r.headers["x-plan-status"] == "no_path"


def test_lidar_with_left_image_fusion(client: TestClient, calib_text) -> None:
    points, _ = tiny_scan()
    w, h = StereoConfig().image_size
    # Every pixel says "building": every point in view becomes building.
    labels = np.full((h, w), 50, np.uint16)
    files = {
        "scan": ("s.bin", points.tobytes()),
        "left": ("l.png", png_bytes(np.zeros((h, w, 3), np.uint8)), "image/png"),
        "labels": ("l_labels.png", png_bytes(labels), "image/png"),
        "calib": ("calib.txt", calib_text.encode(), "text/plain"),
    }
    r = client.post(
        "/plan", files=files, data={"goal": "3,0", "unknown": "free", "include": "semantic"}
    )
    assert r.status_code == 200, r.text
    sem = decode_layer(r.json()["semantic_input"])
    assert set(np.unique(sem)) == {0, 13} and (sem == 13).sum() > 1000
    assert r.json()["calib"]["source"] == "upload" and "fusion" in r.json()["timings_ms"]
    # Without labels, the image must be segmented: no model here, so the client must say.
    del files["labels"]
    r = client.post("/plan", files=files, data={"goal": "3,0", "unknown": "free"})
    assert error_of(r)[:2] == (422, "labels")


def _stereo_files(labels: np.ndarray | None = None, fmt: str = "png") -> dict:
    left, right = stereo_pair()
    h, w = left.shape[:2]
    calib = kitti_calib(StereoConfig(width=w, height=h, cx=w / 2, cy=h / 2))
    files = {
        "left": ("l.png", png_bytes(left), "image/png"),
        "right": ("r.png", png_bytes(right), "image/png"),
        "calib": ("calib.txt", format_calib_text(calib).encode(), "text/plain"),
    }
    if labels is not None:
        files["labels"] = ("labels.png", png_bytes(labels), "image/png")
    return files


def test_stereo_with_labels(client: TestClient) -> None:
    left, _ = stereo_pair()
    files = _stereo_files(np.full(left.shape[:2], 50, np.uint16))
    r = client.post(
        "/plan", files=files, data={"goal": "10,0", "unknown": "free", "include": "semantic"}
    )
    assert r.status_code == 200, r.text
    sem = decode_layer(r.json()["semantic_input"])
    rows, cols = np.nonzero(sem == 13)
    assert len(cols) > 20
    # The plane sits fx * B / d metres in front of the camera, 0.27 m ahead of the lidar.
    cfg = StereoConfig()
    depth = cfg.fx * (cfg.p2_tx - cfg.p3_tx) / cfg.fx / STEREO_DISPARITY + 0.27
    assert np.median(cols) == pytest.approx(depth / G.resolution, abs=2)
    assert "stereo" in r.json()["timings_ms"]


def test_stereo_labels_formats(client: TestClient) -> None:
    left, _ = stereo_pair()
    h, w = left.shape[:2]
    data = {"goal": "10,0", "unknown": "free", "include": "semantic"}
    cityscapes_ids = np.full((h, w), 2, np.uint8)  # Cityscapes building
    colour = np.zeros((h, w, 3), np.uint8)
    colour[:] = (70, 70, 70)  # Cityscapes building colour
    kitti_colour = np.zeros((h, w, 3), np.uint8)
    kitti_colour[:] = (255, 200, 0)  # SemanticKITTI building colour
    for img, fmt in ((cityscapes_ids, "cityscapes_train"), (colour, "cityscapes_rgb"),
                     (kitti_colour, "kitti_rgb")):  # fmt: skip
        r = client.post("/plan", files=_stereo_files(img), data={**data, "labels_format": fmt})
        assert r.status_code == 200, (fmt, r.text)
        assert set(np.unique(decode_layer(r.json()["semantic_input"]))) == {0, 13}, fmt
    r = client.post(
        "/plan", files=_stereo_files(kitti_colour), data={**data, "labels_format": "kitti_raw"}
    )
    assert error_of(r)[:2] == (422, "labels")


def test_stereo_without_labels_needs_a_segmenter(client: TestClient) -> None:
    r = client.post("/plan", files=_stereo_files(), data={"goal": "10,0", "unknown": "free"})
    code, field, reason = error_of(r)
    assert (code, field) == (422, "labels") and "segmentation" in reason


def _bev_png() -> bytes:
    cls = np.zeros(G.shape, np.uint8)
    cls[110:146, 20:240] = 9  # road band along x
    cls[60:100, 100:130] = 13  # a building on the left
    return png_bytes(render_bev(cls, hull_mask(cls)))


def test_bev_plan_png_panel(client: TestClient) -> None:
    data = {"goal": "40,0", "start": "5,0", "unknown": "free", "format": "png"}
    r = client.post("/plan", files={"bev": ("b.png", _bev_png(), "image/png")}, data=data)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[1] >= 3 * 2 * G.cols and img.shape[0] > 2 * G.rows
    assert float(r.headers["x-path-length-m"]) == pytest.approx(35.0, abs=0.01)


def test_bev_plan_json_panel_matches_png(client: TestClient) -> None:
    files = {"bev": ("b.png", _bev_png(), "image/png")}
    data = {"goal": "40,0", "unknown": "free"}
    js = client.post("/plan", files=files, data={**data, "include": "panel"}).json()
    png = client.post("/plan", files=files, data={**data, "format": "png"}).content
    assert base64.b64decode(js["panel_png"]) == png
    assert js["input"] == "bev" and js["calib"] is None


# -- POST /plan: bad input -------------------------------------------------------------------


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


GIF = b"GIF89a" + bytes(20)


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("nothing", (422, None)),
        ("scan_alone", (422, "labels")),
        ("left_alone", (422, "right")),
        ("right_alone", (422, "left")),
        ("calib_alone", (422, "calib")),
        ("bev_and_scan", (422, "scan")),
        ("scan_and_right", (422, "right")),
        ("unknown_field", (422, "colour")),
        ("file_twice", (422, "scan")),
        ("undecodable_left", (422, "left")),
        ("gif_left", (415, "left")),
        ("size_mismatch", (422, "right")),
        ("bin_not_16", (422, "scan")),
        ("nan_points", (422, "scan")),
        ("inf_points", (422, "scan")),
        ("empty_scan", (422, "scan")),
        ("labels_length", (422, "labels")),
        ("labels_not_4", (422, "labels")),
        ("bad_calib", (422, "calib")),
        ("binary_calib", (422, "calib")),
        ("start_outside", (422, "start")),
        ("goal_outside", (422, "goal")),
        ("goal_behind", (422, "goal")),
        ("goal_in_wall", (422, "goal")),
        ("goal_not_numbers", (422, "goal")),
        ("goal_nan", (422, "goal")),
        ("goal_missing", (422, "goal")),
        ("bad_unknown", (422, "unknown")),
        ("bad_format", (422, "format")),
        ("bad_include", (422, "include")),
        ("bad_labels_format", (422, "labels_format")),
        ("scan_as_text", (415, "scan")),
        ("left_as_pdf_type", (415, "left")),
        ("bev_wrong_size", (422, "bev")),
        ("huge_png", (422, "left")),
        ("huge_jpeg", (422, "right")),
        ("upload_too_big", (413, "scan")),
    ],
)
def test_bad_input(client: TestClient, lidar_files, case: str, expect) -> None:
    points, labels = tiny_scan()
    left, right = stereo_pair()
    files: dict = dict(lidar_files)
    data: dict = {"goal": "40,0", "unknown": "free"}
    if case == "nothing":
        files = None
    elif case == "scan_alone":
        files = {"scan": lidar_files["scan"]}
    elif case == "left_alone":
        files = {"left": ("l.png", png_bytes(left), "image/png")}
    elif case == "right_alone":
        files = {"right": ("r.png", png_bytes(right), "image/png")}
    elif case == "calib_alone":
        files = {"calib": ("calib.txt", b"P0: 1", "text/plain")}
    elif case == "bev_and_scan":
        files = {"bev": ("b.png", _bev_png(), "image/png"), "scan": lidar_files["scan"]}
    elif case == "scan_and_right":
        files = {**lidar_files, "right": ("r.png", png_bytes(right), "image/png")}
    elif case == "unknown_field":
        data["colour"] = "red"
    elif case == "file_twice":
        files = [("scan", lidar_files["scan"]), ("scan", lidar_files["scan"]),
                 ("labels", lidar_files["labels"])]  # fmt: skip
    elif case == "undecodable_left":
        files = {"left": ("l.png", b"\x89PNG\r\n\x1a\n" + bytes(50), "image/png"),
                 "right": ("r.png", png_bytes(right), "image/png")}  # fmt: skip
    elif case == "gif_left":
        files = {"left": ("l.gif", GIF), "right": ("r.png", png_bytes(right), "image/png")}
    elif case == "size_mismatch":
        files = {"left": ("l.jpg", _jpeg(left), "image/jpeg"),
                 "right": ("r.png", png_bytes(right[:, :-8]), "image/png")}  # fmt: skip
    elif case == "bin_not_16":
        files = {**lidar_files, "scan": ("s.bin", points.tobytes()[:-4])}
    elif case in ("nan_points", "inf_points"):
        bad = points.copy()
        bad[7, 1] = np.nan if case == "nan_points" else np.inf
        files = {**lidar_files, "scan": ("s.bin", bad.tobytes())}
    elif case == "empty_scan":
        files = {"scan": ("s.bin", b""), "labels": ("s.label", b"")}
    elif case == "labels_length":
        files = {**lidar_files, "labels": ("s.label", labels[:-1].tobytes())}
    elif case == "labels_not_4":
        files = {**lidar_files, "labels": ("s.label", labels.tobytes()[:-2])}
    elif case == "bad_calib":
        files = {**lidar_files, "calib": ("calib.txt", b"P0: 1 2 3\nTr: x", "text/plain")}
    elif case == "binary_calib":
        files = {**lidar_files, "calib": ("calib.txt", b"\xff\xfe\x00\x81")}
    elif case == "start_outside":
        data["start"] = "-5,0"
    elif case == "goal_outside":
        data["goal"] = "60,0"
    elif case == "goal_behind":
        data["goal"] = "10,-30"
    elif case == "goal_in_wall":
        data["goal"] = f"{WALL_X + 0.1},3.5"
    elif case == "goal_not_numbers":
        data["goal"] = "ten,five"
    elif case == "goal_nan":
        data["goal"] = "nan,0"
    elif case == "goal_missing":
        del data["goal"]
    elif case == "bad_unknown":
        data["unknown"] = "maybe"
    elif case == "bad_format":
        data["format"] = "tiff"
    elif case == "bad_include":
        data["include"] = "semantic,everything"
    elif case == "bad_labels_format":
        data["labels_format"] = "pascal"
    elif case == "scan_as_text":
        files = {**lidar_files, "scan": ("s.txt", points.tobytes(), "text/plain")}
    elif case == "left_as_pdf_type":
        files = {"left": ("l.png", png_bytes(left), "application/pdf"),
                 "right": ("r.png", png_bytes(right), "image/png")}  # fmt: skip
    elif case == "bev_wrong_size":
        files = {"bev": ("b.png", png_bytes(np.zeros((100, 100, 3), np.uint8)), "image/png")}
    elif case in ("huge_png", "huge_jpeg"):
        # Headers claiming 20000 x 20000 px: refused before anything is decoded.
        png = bytearray(png_bytes(left))
        png[16:24] = (20000).to_bytes(4, "big") * 2
        jpg = bytearray(_jpeg(right))
        sof = jpg.index(b"\xff\xc0")
        jpg[sof + 5 : sof + 9] = (20000).to_bytes(2, "big") * 2
        files = {"left": ("l.png", bytes(png) if case == "huge_png" else png_bytes(left)),
                 "right": ("r.jpg", bytes(jpg) if case == "huge_jpeg" else png_bytes(right))}  # fmt: skip
    elif case == "upload_too_big":  # the session app allows 2 MB per file
        files = {**lidar_files, "scan": ("s.bin", bytes(16 * (2 * 1024 * 1024 // 16 + 1)))}
    if files is None:
        # A multipart body holding only the goal, no file.
        r = client.post(
            "/plan",
            content=b'--b\r\nContent-Disposition: form-data; name="goal"\r\n\r\n40,0\r\n--b--\r\n',
            headers={"content-type": "multipart/form-data; boundary=b"},
        )
    else:
        r = client.post("/plan", files=files, data=data)
    code, field, reason = error_of(r)
    assert (code, field) == expect, reason
    assert reason


def test_not_multipart_is_415(client: TestClient) -> None:
    r = client.post("/plan", json={"goal": "40,0"})
    assert error_of(r)[:2] == (415, None)
    r = client.post("/plan", data={"goal": "40,0"})  # urlencoded
    assert error_of(r)[:2] == (415, None)


def test_malformed_multipart_is_a_documented_400(client: TestClient) -> None:
    boundary = "7c5156fb04a2177cf9e322ad31ebde44"
    body = f"--{boundary}\r\nNone--{boundary}--\r\n".encode()
    r = client.post(
        "/plan",
        content=body,
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    code, field, reason = error_of(r)
    assert (code, field) == (400, None)
    assert "multipart" in reason.lower()


def test_upload_limits_are_413() -> None:
    app = create_app(ServiceSettings(max_upload_mb=0.001, warmup=False))
    with TestClient(app) as c:
        # One file over the per-file limit: named.
        r = c.post("/plan", files={"scan": ("s.bin", bytes(16 * 1000))}, data={"goal": "1,0"})
        assert error_of(r)[:2] == (413, "scan")
        # A body over the limit for the whole request is refused before it is parsed.
        r = c.post("/plan", files={"scan": ("s.bin", bytes(2 * 1024 * 1024))}, data={"goal": "1,0"})
        assert error_of(r)[:2] == (413, None)

        # Streamed without a Content-Length: counted as it arrives.
        def chunks():
            yield b'--b\r\nContent-Disposition: form-data; name="scan"; filename="s.bin"\r\n\r\n'
            for _ in range(40):
                yield bytes(64 * 1024)
            yield b"\r\n--b--\r\n"

        r = c.post(
            "/plan", content=chunks(), headers={"content-type": "multipart/form-data; boundary=b"}
        )
        assert error_of(r)[:2] == (413, None)


def test_unknown_route_and_method_use_the_error_shape(client: TestClient) -> None:
    assert error_of(client.get("/nope"))[:2] == (404, None)
    assert error_of(client.get("/plan"))[:2] == (405, None)


def test_busy_pool_answers_503_with_retry_after(settings, lidar_files, monkeypatch) -> None:
    gate = threading.Event()
    started = threading.Event()
    real = plan_routes.run_job

    def slow_job(*args):
        started.set()
        gate.wait(10)
        return real(*args)

    monkeypatch.setattr(plan_routes, "run_job", slow_job)
    one = settings.model_copy(update={"workers": 1, "queue": 0, "retry_after_s": 3})
    with TestClient(create_app(one)) as c:
        wait_ready(c)
        data = {"goal": "40,0", "unknown": "free"}
        results: list = []
        t = threading.Thread(target=lambda: results.append(c.post("/plan", files=lidar_files, data=data)))
        t.start()
        try:
            assert started.wait(10)
            r = c.post("/plan", files=lidar_files, data=data)
            assert error_of(r)[0] == 503 and r.headers["retry-after"] == "3"
        finally:
            gate.set()
            t.join(10)
        assert results and results[0].status_code == 200
        # The slot is free again.
        assert c.post("/plan", files=lidar_files, data=data).status_code == 200


def test_images_without_labels_go_through_the_segmenter(tmp_path, settings) -> None:
    import torch

    from perception.segmentation.deeplab import build_deeplabv3plus

    torch.manual_seed(0)
    seg = tmp_path / "deeplab.pt"
    torch.save(build_deeplabv3plus("mobilenet", num_classes=20).state_dict(), seg)
    with_seg = settings.model_copy(
        update={"seg_weights": seg, "segmenter": True, "warmup": False}
    )
    points, _ = tiny_scan()
    small_left = np.random.default_rng(0).integers(0, 255, (48, 160, 3), dtype=np.uint8)
    files = {"scan": ("s.bin", points.tobytes()), "left": ("l.png", png_bytes(small_left))}
    with TestClient(create_app(with_seg)) as c:
        wait_ready(c)
        assert c.get("/readyz").json()["models"]["segmenter"]["loaded"]
        # A scan with only a left image: the segmenter labels the pixels the points fall on.
        r = c.post("/plan", files=files, data={"goal": "10,0", "unknown": "free"})
        assert r.status_code == 200, r.text
        assert r.json()["timings_ms"]["segmentation"] > 0


def test_docs_work_offline(client: TestClient) -> None:
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        assert "cdn.jsdelivr" not in r.text and "unpkg.com" not in r.text
    html = client.get("/docs").text
    js = html.split('src="')[1].split('"')[0]
    assert client.get(js).status_code == 200  # the Swagger UI script is served locally
