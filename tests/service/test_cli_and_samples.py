"""``imagine serve`` / ``imagine client`` argument handling, and the shipped samples."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from perception.io import read_calib, read_image, read_labels, read_scan
from perception.render import read_bev_png
from service.cli import main
from service.samples.make_samples import SAMPLES, build_scene

SAMPLE_FILES = ("scan.bin", "scan.label", "left.png", "right.png", "left_labels.png",
                "calib.txt", "bev.png")  # fmt: skip


def test_serve_refuses_a_missing_weights_file(tmp_path, capsys) -> None:
    assert main(["serve", "--weights", str(tmp_path / "nope.pt")]) == 2
    err = capsys.readouterr().err
    assert "nope.pt" in err and "no such file" in err and "Traceback" not in err


def test_serve_refuses_seg_weights_with_no_segmenter(tmp_path, capsys) -> None:
    seg = tmp_path / "seg.pt"
    seg.write_bytes(b"x")
    assert main(["serve", "--seg-weights", str(seg), "--no-segmenter"]) == 2
    err = capsys.readouterr().err
    assert "--no-segmenter" in err and "Traceback" not in err


def test_serve_rejects_bad_numbers(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--workers", "0"])
    assert exc.value.code == 2 and "--workers" in capsys.readouterr().err


def test_client_reports_a_folder_without_frames(tmp_path, capsys) -> None:
    code = main(["client", "--url", "http://127.0.0.1:9", "--inputs", str(tmp_path),
                 "--out", str(tmp_path / "out")])  # fmt: skip
    assert code == 2 and "no frames found" in capsys.readouterr().err


def test_samples_are_small_and_readable() -> None:
    total = sum((SAMPLES / name).stat().st_size for name in SAMPLE_FILES)
    assert total < 2 * 1024 * 1024
    points = read_scan(SAMPLES / "scan.bin")
    assert len(read_labels(SAMPLES / "scan.label", len(points))) == len(points) > 10_000
    left, right = read_image(SAMPLES / "left.png"), read_image(SAMPLES / "right.png")
    assert left.shape == right.shape == (375, 1242, 3)
    classes, mask = read_bev_png(SAMPLES / "bev.png")
    assert classes.shape == (256, 256) and mask.any() and (classes > 0).any()
    assert read_calib(SAMPLES / "calib.txt").focal == pytest.approx(721.5377)


def test_sample_scene_is_deterministic() -> None:
    a, b = build_scene(3), build_scene(3)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.tri_albedo, b.tri_albedo)
    assert not np.array_equal(a.tri_albedo, build_scene(4).tri_albedo)


@pytest.mark.parametrize("kind", ["lidar", "stereo", "bev"])
def test_samples_plan_through_the_service(client: TestClient, kind: str) -> None:
    def f(name: str, ctype: str = "application/octet-stream"):
        return (name, (SAMPLES / name).read_bytes(), ctype)

    files = {
        "lidar": {"scan": f("scan.bin"), "labels": f("scan.label")},
        "stereo": {"left": f("left.png", "image/png"), "right": f("right.png", "image/png"),
                   "labels": f("left_labels.png", "image/png"),
                   "calib": f("calib.txt", "text/plain")},  # fmt: skip
        "bev": {"bev": f("bev.png", "image/png")},
    }[kind]
    r = client.post("/plan", files=files, data={"goal": "30,0", "unknown": "free"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ok" and body["path"]["length_m"] >= 30.0 - 0.2
    occ = np.array(body["occupancy"]["data"]).reshape(256, 256)
    assert (occ == 100).sum() > 50 and (occ == 0).sum() > 1000
