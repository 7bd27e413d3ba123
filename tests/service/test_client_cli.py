"""``imagine client``: the shipped samples are found, ``--labels-format`` reaches the service,
``--inputs`` (with the deprecated ``--pairs``), and the documented defaults."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

import service.client as client_mod
from perception.io.decode import LabelsFormat
from service.cli import main
from service.cli_commands import LABELS_FORMATS
from service.client import ClientConfig, find_frames, run_client
from service.samples.make_samples import SAMPLES


def test_the_shipped_samples_are_found() -> None:
    frames = {f.name: f for f in find_frames(SAMPLES)}
    assert sorted(frames) == ["scan", "stereo"]
    stereo = frames["stereo"]
    assert stereo.kind == "stereo"
    assert stereo.files == {"left": SAMPLES / "left.png", "right": SAMPLES / "right.png",
                            "labels": SAMPLES / "left_labels.png",
                            "calib": SAMPLES / "calib.txt"}  # fmt: skip
    assert frames["scan"].files == {"scan": SAMPLES / "scan.bin", "labels": SAMPLES / "scan.label",
                                    "calib": SAMPLES / "calib.txt"}  # fmt: skip
    assert [f.name for f in find_frames(SAMPLES, "stereo")] == ["stereo"]
    assert [f.name for f in find_frames(SAMPLES, "lidar")] == ["scan"]


def test_a_bare_pair_needs_its_right_image(tmp_path: Path) -> None:
    (tmp_path / "left.png").write_bytes(b"")
    with pytest.raises(ValueError, match="no frames"):
        find_frames(tmp_path)
    (tmp_path / "right.jpg").write_bytes(b"")
    (tmp_path / "labels.png").write_bytes(b"")
    (frame,) = find_frames(tmp_path)
    assert frame.name == "stereo" and frame.files["labels"] == tmp_path / "labels.png"


def _ok_response(fields: list[dict[str, str]]):  # noqa: ANN202 - a MockTransport handler
    panel = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()

    def handler(request: httpx.Request) -> httpx.Response:
        # Read back the multipart form fields the client sent (not the files).
        body = request.read()
        boundary = request.headers["content-type"].split("boundary=")[1].encode()
        form: dict[str, str] = {}
        for part in body.split(b"--" + boundary):
            head, _, value = part.partition(b"\r\n\r\n")
            if b"filename=" in head or b'name="' not in head:
                continue
            name = head.split(b'name="')[1].split(b'"')[0].decode()
            form[name] = value.rstrip(b"\r\n").decode()
        fields.append(form)
        return httpx.Response(200, json={"status": "ok", "input": "stereo",
                                         "panel_png": base64.b64encode(panel).decode()})

    return handler


def test_labels_format_is_sent_with_stereo_labels(tmp_path: Path) -> None:
    fields: list[dict[str, str]] = []
    cfg = ClientConfig(url="http://service", unknown="free", labels_format="cityscapes_train")
    results = run_client(find_frames(SAMPLES), cfg, tmp_path,
                         transport=httpx.MockTransport(_ok_response(fields)))  # fmt: skip
    assert all(r.ok for r in results), [r.error for r in results]
    by_kind = {("labels_format" in f): f for f in fields}
    assert by_kind[True]["labels_format"] == "cityscapes_train"
    assert by_kind[True]["unknown"] == "free"
    assert False in by_kind  # the scan's labels are lidar labels: no labels_format field
    assert json.loads((tmp_path / "stereo.json").read_text())["status"] == "ok"


@pytest.mark.parametrize("flag", ["--inputs", "--pairs"])
def test_cli_options_reach_the_client(tmp_path, monkeypatch, capsys, flag: str) -> None:
    seen: dict = {}

    def fake_run_client(frames, cfg, out):  # noqa: ANN001, ANN202 - stands in for the network
        seen.update(frames=[f.name for f in frames], cfg=cfg, out=out)
        return []

    monkeypatch.setattr(client_mod, "run_client", fake_run_client)
    code = main(["client", "--url", "http://service", flag, str(SAMPLES), "--out",
                 str(tmp_path), "--labels-format", "kitti_rgb"])  # fmt: skip
    assert code == 0
    assert seen["frames"] == ["scan", "stereo"]
    assert seen["cfg"].labels_format == "kitti_rgb" and seen["cfg"].retries == 6
    err = capsys.readouterr().err
    assert ("--pairs is deprecated, use --inputs" in err) == (flag == "--pairs")


def test_client_help_and_choices(capsys) -> None:
    assert tuple(f.value for f in LabelsFormat) == LABELS_FORMATS
    with pytest.raises(SystemExit):
        main(["client", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--inputs DIR" in text and "--pairs" not in text
    assert "(default 6)" in text and "kitti_raw, default" in text
    with pytest.raises(SystemExit):
        main(["client", "--url", "x", "--out", "y", "--labels-format", "rgb"])
    with pytest.raises(SystemExit):  # one of --inputs / --pairs is required, not both
        main(["client", "--url", "x", "--out", "y", "--inputs", "a", "--pairs", "b"])
