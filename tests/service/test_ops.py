"""Operations: ``/metrics``, request ids, the JSON access log and settings from the environment
(``service.observability``, ``service.settings``, ``imagine serve``)."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from pydantic import ValidationError

from service.app import create_app
from service.cli import build_parser, main
from service.cli_commands import settings_from_args
from service.observability import (
    ACCESS_LOGGER,
    JsonFormatter,
    TextFormatter,
    parse_timings,
    sane_request_id,
)
from service.settings import ServiceSettings
from tests.service.test_app import _bev_png

HEX32 = re.compile(r"[0-9a-f]{32}")
BEV_FILES = {"bev": ("b.png", _bev_png(), "image/png")}
PLAN_DATA = {"goal": "40,0", "start": "5,0", "unknown": "free"}
ACCESS_KEYS = {
    "time", "level", "logger", "message", "request_id", "method", "path", "status", "kind",
    "duration_ms", "stages_ms", "plan_status", "client",
}  # fmt: skip


def samples(client: TestClient) -> dict[tuple[str, frozenset], float]:
    """/metrics parsed: (sample name, labels) -> value."""
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out: dict[tuple[str, frozenset], float] = {}
    for family in text_string_to_metric_families(r.text):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(m: dict, metric: str, /, **labels: str) -> float:
    """The sample ``metric`` with exactly ``labels`` (0 when absent)."""
    return m.get((metric, frozenset(labels.items())), 0.0)


def plan_labels(kind: str, status: int) -> dict[str, str]:
    return {"method": "POST", "path": "/plan", "kind": kind, "status": str(status)}


# -- /metrics ----------------------------------------------------------------------------------


def test_metrics_count_requests_by_kind_and_status(client: TestClient, lidar_files) -> None:
    before = samples(client)
    assert client.post("/plan", files=BEV_FILES, data=PLAN_DATA).status_code == 200
    r = client.post("/plan", files=lidar_files, data={"goal": "30,0", "unknown": "free"})
    assert r.status_code == 200
    # Bad requests: a bev upload with an unparsable goal, and a form with no file at all.
    assert client.post("/plan", files=BEV_FILES, data={"goal": "north"}).status_code == 422
    assert client.post("/plan", files={"calib": ("c.txt", b"x", "text/plain")},
                       data={"goal": "1,0"}).status_code == 422  # fmt: skip
    after = samples(client)

    def delta(metric: str, /, **labels: str) -> float:
        return value(after, metric, **labels) - value(before, metric, **labels)

    assert delta("imagine_requests_total", **plan_labels("bev", 200)) == 1
    assert delta("imagine_requests_total", **plan_labels("lidar", 200)) == 1
    assert delta("imagine_requests_total", **plan_labels("bev", 422)) == 1
    assert delta("imagine_requests_total", **plan_labels("none", 422)) == 1
    assert delta("imagine_request_duration_seconds_count", **plan_labels("bev", 200)) == 1
    assert delta("imagine_request_duration_seconds_sum", **plan_labels("lidar", 200)) > 0
    # The JSON bodies' timings feed the stage histograms: the lidar plan ran these stages.
    for stage in ("decode", "bev", "plan", "total"):
        assert delta("imagine_stage_duration_seconds_count", kind="lidar", stage=stage) == 1
    assert delta("imagine_stage_duration_seconds_count", kind="bev", stage="decode") == 1
    assert delta("imagine_stage_duration_seconds_count", kind="bev", stage="inpaint") == 0
    assert delta("imagine_plans_total", kind="bev", plan_status="ok") == 1
    # The /metrics GET before this one was counted too.
    ops = {"method": "GET", "path": "/metrics", "kind": "none", "status": "200"}
    assert delta("imagine_requests_total", **ops) == 1


def test_png_plans_report_their_render_stage_from_the_timings_header(client) -> None:
    before = samples(client)
    r = client.post("/plan", files=BEV_FILES, data={**PLAN_DATA, "format": "png"})
    assert r.status_code == 200 and "render=" in r.headers["x-timings-ms"]
    after = samples(client)
    key = ("imagine_stage_duration_seconds_count", frozenset({"kind": "bev", "stage": "render"}.items()))
    assert after[key] - before.get(key, 0.0) == 1
    render_ms = parse_timings(r.headers["x-timings-ms"], None)["render"]
    assert render_ms > 0


def test_metrics_report_models_pool_and_readiness(client: TestClient) -> None:
    m = samples(client)
    version = client.get("/version").json()["models"]["inpainter"]["version"]
    info = {"model": "inpainter", "loaded": "true", "name": "tiny-random", "version": version}
    assert value(m, "imagine_model_info", **info) == 1
    assert value(m, "imagine_model_info", model="segmenter", loaded="false", name="",
                 version="") == 1  # fmt: skip
    assert value(m, "imagine_ready") == 1
    # The session app: workers=2, queue=4, so in-flight limit 2 + 4 + 2.
    assert value(m, "imagine_pool_workers") == 2 and value(m, "imagine_pool_capacity") == 6
    assert value(m, "imagine_plan_inflight_limit") == 8
    assert value(m, "imagine_build_info", version=client.app.version, api="1") == 1
    assert any(name == "process_cpu_seconds_total" for name, _ in m)


def test_queue_depth_gauges_follow_the_pool() -> None:
    app = create_app(ServiceSettings(workers=1, queue=2, warmup=False, segmenter=False))
    pool = app.state.runtime.pool
    gate = threading.Event()
    jobs = [threading.Thread(target=asyncio.run, args=(pool.run(gate.wait, 10),))
            for _ in range(2)]  # fmt: skip
    c = TestClient(app)  # no lifespan needed for /metrics
    try:
        for job in jobs:
            job.start()
        deadline = time.monotonic() + 5
        while pool.pending < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        m = samples(c)
        assert value(m, "imagine_pool_pending") == 2 and value(m, "imagine_pool_queued") == 1
    finally:
        gate.set()
        for job in jobs:
            job.join(timeout=10)
    m = samples(c)
    assert value(m, "imagine_pool_pending") == 0 and value(m, "imagine_pool_queued") == 0
    pool.shutdown()


def test_every_app_has_its_own_registry() -> None:
    a = TestClient(create_app(ServiceSettings(warmup=False)))
    b = TestClient(create_app(ServiceSettings(warmup=False)))  # no duplicate registration
    for _ in range(3):
        a.get("/healthz")
    health = {"method": "GET", "path": "/healthz", "kind": "none", "status": "200"}
    assert value(samples(a), "imagine_requests_total", **health) == 3
    assert value(samples(b), "imagine_requests_total", **health) == 0


def test_metrics_can_be_turned_off() -> None:
    c = TestClient(create_app(ServiceSettings(warmup=False, metrics=False)))
    r = c.get("/metrics")
    assert r.status_code == 404 and "metrics are off" in r.json()["error"]["reason"]
    assert HEX32.fullmatch(r.json()["error"]["request_id"])


# -- request ids ---------------------------------------------------------------------------


def test_request_id_is_echoed_when_sent_and_generated_when_not(client: TestClient) -> None:
    r = client.get("/healthz", headers={"X-Request-ID": "lb-7f3a:42/retry=1"})
    assert r.headers["x-request-id"] == "lb-7f3a:42/retry=1"
    ids = {client.get("/healthz").headers["x-request-id"] for _ in range(3)}
    assert len(ids) == 3 and all(HEX32.fullmatch(i) for i in ids)
    # Not sane: too long, or with spaces: replaced by a generated one.
    for bad in ("x" * 129, "two words", ""):
        got = client.get("/healthz", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert HEX32.fullmatch(got), bad
    assert sane_request_id("x" * 128) == "x" * 128 and sane_request_id("a\tb") is None


def test_request_id_in_a_422_body(client: TestClient) -> None:
    r = client.post("/plan", files=BEV_FILES, data={"goal": "north"},
                    headers={"X-Request-ID": "req-422"})  # fmt: skip
    err = r.json()["error"]
    assert r.status_code == 422 and err["field"] == "goal"
    assert err["request_id"] == r.headers["x-request-id"] == "req-422"
    r = client.post("/plan", data={"goal": "1,0"}, files={"left": ("l.png", b"x", "image/png")})
    assert r.status_code == 422
    assert HEX32.fullmatch(r.json()["error"]["request_id"])
    assert r.json()["error"]["request_id"] == r.headers["x-request-id"]


def test_request_id_in_a_413_from_the_upload_guard() -> None:
    # 6 files x 0.01 MB + 1 MB of form room: about 1.06 MB for a whole request.
    c = TestClient(create_app(ServiceSettings(max_upload_mb=0.01, warmup=False)))
    big = b"x" * (2 * 1024 * 1024)
    r = c.post("/plan", content=big, headers={"content-type": "multipart/form-data; boundary=x",
                                              "X-Request-ID": "up-1"})  # fmt: skip
    assert r.status_code == 413 and r.headers["x-request-id"] == "up-1"
    assert r.json()["error"]["request_id"] == "up-1"
    # Without Content-Length (chunked): refused while streaming, still with its id.
    r = c.post("/plan", content=iter([big[: 512 * 1024]] * 4),
               headers={"content-type": "multipart/form-data; boundary=x"})  # fmt: skip
    assert r.status_code == 413
    assert r.json()["error"]["request_id"] == r.headers["x-request-id"]
    assert HEX32.fullmatch(r.headers["x-request-id"])


def _http_scope(request_id: str | None) -> dict:
    headers = [(b"content-type", b"multipart/form-data; boundary=B"), (b"host", b"test")]
    if request_id:
        headers.append((b"x-request-id", request_id.encode()))
    return {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/plan", "raw_path": b"/plan", "root_path": "",
        "query_string": b"", "headers": headers, "client": ("10.1.2.3", 5555),
        "server": ("test", 80),
    }  # fmt: skip


def test_request_id_in_a_503_busy_from_the_inflight_guard() -> None:
    app = create_app(ServiceSettings(max_parsing=1, warmup=False, segmenter=False))
    metrics = app.state.runtime.metrics
    body = b'--B\r\nContent-Disposition: form-data; name="goal"\r\n\r\n1,0\r\n--B--\r\n'
    gate = asyncio.Event()
    sent: dict[str, list[dict]] = {"held": [], "busy": []}

    def sender(key: str):
        async def send(message: dict) -> None:
            sent[key].append(message)

        return send

    async def held_receive() -> dict:
        await gate.wait()  # the first request's upload is slow: it holds the only slot
        return {"type": "http.request", "body": body, "more_body": False}

    async def never_receive() -> dict:
        raise AssertionError("the refused request's body must not be read")

    async def run() -> float:
        held = asyncio.create_task(app(_http_scope("held-1"), held_receive, sender("held")))
        await asyncio.sleep(0.05)
        inflight = metrics.registry.get_sample_value("imagine_plan_inflight")
        await app(_http_scope("busy-1"), never_receive, sender("busy"))
        gate.set()
        await held
        return inflight

    assert asyncio.run(run()) == 1
    start = next(m for m in sent["busy"] if m["type"] == "http.response.start")
    headers = dict(start["headers"])
    assert start["status"] == 503 and headers[b"retry-after"] == b"1"
    assert headers[b"x-request-id"] == b"busy-1"
    err = json.loads(b"".join(m.get("body", b"") for m in sent["busy"][1:]))["error"]
    assert err["status"] == 503 and "busy" in err["reason"] and err["request_id"] == "busy-1"
    held_start = next(m for m in sent["held"] if m["type"] == "http.response.start")
    assert held_start["status"] == 422  # no input files: the held request is answered too
    assert metrics.registry.get_sample_value("imagine_plan_inflight") == 0
    busy = {"method": "POST", "path": "/plan", "kind": "none", "status": "503"}
    assert metrics.registry.get_sample_value("imagine_requests_total", busy) == 1


def test_request_id_in_a_500(monkeypatch) -> None:
    import service.routes.ops as ops

    def broken() -> str:
        raise RuntimeError("boom")

    monkeypatch.setattr(ops, "package_version", broken)
    c = TestClient(create_app(ServiceSettings(warmup=False)), raise_server_exceptions=False)
    r = c.get("/version", headers={"X-Request-ID": "five-hundred"})
    assert r.status_code == 500 and r.headers["x-request-id"] == "five-hundred"
    assert r.json()["error"]["request_id"] == "five-hundred"
    assert "boom" not in r.text


def test_openapi_documents_request_id_and_metrics(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    detail = spec["components"]["schemas"]["ErrorDetail"]["properties"]
    assert {"status", "field", "reason", "request_id"} <= set(detail)
    assert "text/plain" in spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]


# -- the access log ------------------------------------------------------------------------


def _access_lines(caplog: pytest.LogCaptureFixture) -> list[dict]:
    return [json.loads(line) for line in caplog.text.splitlines() if line.strip()]


def test_one_json_access_line_per_request(client: TestClient, caplog) -> None:
    caplog.set_level(logging.INFO, logger=ACCESS_LOGGER)
    caplog.handler.setFormatter(JsonFormatter())
    client.post("/plan", files=BEV_FILES, data=PLAN_DATA, headers={"X-Request-ID": "log-ok"})
    client.post("/plan", files=BEV_FILES, data={"goal": "north"},
                headers={"X-Request-ID": "log-bad"})  # fmt: skip
    lines = [doc for doc in _access_lines(caplog) if doc.get("logger") == ACCESS_LOGGER]
    by_id = {doc["request_id"]: doc for doc in lines}
    assert set(by_id) == {"log-ok", "log-bad"} and len(lines) == 2
    ok, bad = by_id["log-ok"], by_id["log-bad"]
    assert set(ok) == ACCESS_KEYS
    assert (ok["method"], ok["path"], ok["status"], ok["kind"]) == ("POST", "/plan", 200, "bev")
    assert ok["level"] == "info" and ok["client"] == "testclient" and ok["plan_status"] == "ok"
    assert ok["duration_ms"] > 0 and {"decode", "plan", "total"} <= set(ok["stages_ms"])
    assert ok["duration_ms"] >= ok["stages_ms"]["total"]
    assert (bad["status"], bad["kind"], bad["stages_ms"]) == (422, "bev", {})


def test_text_format_and_no_access_log(caplog) -> None:
    caplog.set_level(logging.INFO, logger=ACCESS_LOGGER)
    caplog.handler.setFormatter(TextFormatter())
    TestClient(create_app(ServiceSettings(warmup=False))).get(
        "/healthz", headers={"X-Request-ID": "txt"}
    )
    assert "service.access: GET /healthz 200 none" in caplog.text and "id=txt" in caplog.text
    caplog.clear()
    TestClient(create_app(ServiceSettings(warmup=False, access_log=False))).get("/healthz")
    assert not [r for r in caplog.records if r.name == ACCESS_LOGGER]


# -- settings from the environment ---------------------------------------------------------


def test_environment_configures_the_settings(monkeypatch, tmp_path: Path) -> None:
    ckpt = tmp_path / "inpaint.pt"
    monkeypatch.setenv("IMAGINE_WORKERS", "4")
    monkeypatch.setenv("IMAGINE_WEIGHTS", str(ckpt))
    monkeypatch.setenv("IMAGINE_MAX_UPLOAD_MB", "3.5")
    monkeypatch.setenv("IMAGINE_LOG_FORMAT", "text")
    monkeypatch.setenv("IMAGINE_METRICS", "false")
    monkeypatch.setenv("IMAGINE_MAX_PARSING", "")  # empty: unset
    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(tmp_path / "elsewhere"))  # not a field
    s = ServiceSettings()
    assert (s.workers, s.weights, s.max_upload_mb) == (4, ckpt, 3.5)
    assert (s.log_format, s.metrics, s.max_parsing) == ("text", False, None)
    assert s.max_upload_bytes == int(3.5 * 1024 * 1024)
    assert ServiceSettings(workers=2).workers == 2  # a keyword beats the environment
    with pytest.raises(ValidationError):
        s.workers = 8  # frozen
    monkeypatch.setenv("IMAGINE_WORKERS", "0")
    with pytest.raises(ValidationError):
        ServiceSettings()


def test_a_serve_flag_beats_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("IMAGINE_WORKERS", "4")
    monkeypatch.setenv("IMAGINE_QUEUE", "3")
    monkeypatch.setenv("IMAGINE_TORCH_THREADS", "0")
    parser = build_parser()
    s = settings_from_args(parser.parse_args(["serve", "--workers", "2"]))
    assert (s.workers, s.queue, s.torch_threads) == (2, 3, None)
    s = settings_from_args(parser.parse_args(["serve"]))
    assert (s.workers, s.queue, s.port, s.stereo) == (4, 3, 8000, "sgbm")  # env, then defaults
    s = settings_from_args(parser.parse_args(["serve", "--torch-threads", "2", "--no-metrics"]))
    assert (s.torch_threads, s.metrics, s.workers) == (2, False, 4)


def test_serve_runs_uvicorn_with_the_merged_settings(monkeypatch) -> None:
    import uvicorn

    import service.observability as obs

    calls: dict = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.update(app=app, **kw))
    monkeypatch.setattr(obs, "configure_logging", lambda fmt, level: calls.update(log=(fmt, level)))
    monkeypatch.setenv("IMAGINE_HOST", "0.0.0.0")
    monkeypatch.setenv("IMAGINE_PORT", "9000")
    monkeypatch.setenv("IMAGINE_WORKERS", "3")
    monkeypatch.setenv("IMAGINE_LOG_FORMAT", "json")
    assert main(["serve", "--port", "9001", "--log-format", "text", "--no-segmenter"]) == 0
    assert (calls["host"], calls["port"], calls["log"]) == ("0.0.0.0", 9001, ("text", "info"))
    assert calls["access_log"] is False and calls["log_config"] is None
    settings = calls["app"].state.runtime.settings
    assert (settings.workers, settings.segmenter) == (3, False)


def test_serve_names_the_variable_at_fault(monkeypatch, tmp_path, capsys) -> None:
    monkeypatch.setenv("IMAGINE_WORKERS", "0")
    assert main(["serve"]) == 2
    err = capsys.readouterr().err
    assert "IMAGINE_WORKERS" in err and "Traceback" not in err
    monkeypatch.delenv("IMAGINE_WORKERS")
    monkeypatch.setenv("IMAGINE_WEIGHTS", str(tmp_path / "gone.pt"))
    assert main(["serve"]) == 2
    err = capsys.readouterr().err
    assert "IMAGINE_WEIGHTS" in err and "gone.pt" in err and "no such file" in err


def test_deployment_files_name_only_real_settings() -> None:
    yaml = pytest.importorskip("yaml")
    root = Path(__file__).resolve().parents[2]
    k8s = [root / "docker" / "k8s" / f"{n}.yaml" for n in ("configmap", "deployment", "service")]
    docs = [yaml.safe_load(p.read_text()) for p in k8s]
    kinds = {d["kind"]: d for d in docs}
    assert set(kinds) == {"ConfigMap", "Deployment", "Service"}
    env = kinds["ConfigMap"]["data"]
    fields = set(ServiceSettings.model_fields)
    named = set(re.findall(r"IMAGINE_([A-Z_]+)", (root / "docker" / "Dockerfile").read_text()))
    named |= {n for p in k8s for n in re.findall(r"IMAGINE_([A-Z_]+)", p.read_text())}
    assert {n.lower() for n in named} - {"weights_dir"} <= fields
    # The ConfigMap's values are valid settings, and match the probes and the 2-core request.
    s = ServiceSettings(**{k.removeprefix("IMAGINE_").lower(): v for k, v in env.items()})
    pod = kinds["Deployment"]["spec"]["template"]
    container = pod["spec"]["containers"][0]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["resources"]["requests"]["cpu"] == "2" and s.workers == 2
    assert container["ports"][0]["containerPort"] == s.port
    assert pod["metadata"]["annotations"]["prometheus.io/port"] == str(s.port)
    assert container["envFrom"][0]["configMapRef"]["name"] == kinds["ConfigMap"]["metadata"]["name"]


def test_the_image_copies_what_the_install_needs() -> None:
    """No container engine here: check statically that the Dockerfile's COPY lines bring
    every file `pip install` reads (package discovery lives in setup.py) and every package."""
    root = Path(__file__).resolve().parents[2]
    text = (root / "docker" / "Dockerfile").read_text()
    copied: set[str] = set()
    for line in text.splitlines():
        if line.startswith("COPY "):
            copied |= {p.rstrip("/").removeprefix("./") for p in line.split()[1:-1]}
    assert {"pyproject.toml", "setup.py", "constraints.txt", "README.md"} <= copied
    assert {"perception", "planning", "service", "weights"} <= copied
    ignored = (root / "docker" / "Dockerfile.dockerignore").read_text().split()
    assert not {"setup.py", "pyproject.toml", "weights", "perception"} & set(ignored)
