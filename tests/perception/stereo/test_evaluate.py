"""``imagine eval-stereo`` / ``evaluate_stereo`` on a one-frame sequence rendered from a toy
scene (a road plane and a building front), with lidar, voxel-free world truth and stereo GT."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from perception.atomic import atomic_save_npz
from perception.grid import DEFAULT_GRID
from perception.io import write_calib, write_labels, write_scan
from perception.labels import raw_to_train
from perception.segmentation.deeplab import build_deeplabv3plus
from perception.stereo.evaluate import evaluate_stereo, stereo_frames
from perception.stereo.sgbm import SgbmConfig
from perception.synth.lidar import LidarConfig, MeshScene, simulate_scan
from perception.synth.stereo import StereoConfig, disparity_to_png16, kitti_calib, render_stereo
from service.cli import main
from tests.perception.synth.toyworld import Part, toy_mesh

CAM = StereoConfig(width=400, height=120, fx=360.0, fy=360.0, cx=200.0, cy=60.0,
                   p1_tx=-360.0 * 0.537, p2_tx=360.0 * 0.0622, p3_tx=-360.0 * 0.4706)
WALL_X = 22.0


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    seq = root / "sequences" / "10"
    for d in ("image_2", "image_3", "disparity", "semantic_2", "velodyne", "labels",
              "bev_truth"):
        (seq / d).mkdir(parents=True)
    mesh = toy_mesh([
        Part((-100.0, -100.0, 0.0), (100.0, 100.0, 0.0), 40, albedo=(0.7, 0.7, 0.7)),
        Part((WALL_X, -3.0, 0.0), (WALL_X + 2.0, 3.0, 3.0), 50, albedo=(0.6, 0.5, 0.4)),
    ])
    scene = MeshScene(mesh)
    pose = np.eye(4)
    pose[2, 3] = 1.73
    calib = kitti_calib(CAM)
    write_calib(seq / "calib.txt", calib)
    f = render_stereo(scene, pose, CAM, np.random.default_rng(0), calib)
    cv2.imwrite(str(seq / "image_2" / "000000.png"), f.left[:, :, ::-1])
    cv2.imwrite(str(seq / "image_3" / "000000.png"), f.right[:, :, ::-1])
    cv2.imwrite(str(seq / "disparity" / "000000.png"), disparity_to_png16(f.disparity))
    cv2.imwrite(str(seq / "semantic_2" / "000000.png"), f.semantic)
    scan = simulate_scan(scene, pose, LidarConfig(azimuth_steps=1024), np.random.default_rng(1))
    write_scan(seq / "velodyne" / "000000.bin", scan.points)
    write_labels(seq / "labels" / "000000.label", scan.labels)
    truth = np.full(DEFAULT_GRID.shape, 9, np.uint8)  # road everywhere ...
    rows, cols = np.indices(DEFAULT_GRID.shape)
    x, y = DEFAULT_GRID.cell_to_xy(rows, cols)
    truth[(x >= WALL_X) & (x < WALL_X + 2) & (np.abs(y) < 3)] = 13  # ... and the building
    atomic_save_npz(seq / "bev_truth" / "000000.npz", classes=truth)
    return root, raw_to_train(f.semantic)


def test_scores_of_a_perfect_segmenter_and_true_geometry(data):
    root, true_px = data
    ev = evaluate_stereo(root, ["10"], lambda rgb: true_px, sgbm=SgbmConfig(num_disparities=48),
                         progress=False)
    r = ev.to_dict()
    assert r["frames"] == ["10/000000"]
    sgbm = r["disparity"]["sgbm"]
    assert sgbm["epe_px"] < 0.5 and sgbm["d1_all"] < 0.02 and sgbm["density"] > 0.8
    assert r["segmentation"]["miou"] == 1.0 and set(r["segmentation"]["class_iou"]) == {
        "road", "building"}
    bev = r["bev"]
    assert set(bev) == {"stereo_sgbm_seg", "stereo_sgbm_truelabels",
                        "stereo_truedisp_truelabels", "lidar"}
    # With a perfect segmenter the segmenter's map is the true-label map.
    assert bev["stereo_sgbm_seg"]["miou_own_world"] == bev["stereo_sgbm_truelabels"][
        "miou_own_world"]
    # True disparity and labels reproduce the world truth on the cells they see (a few wall
    # points fall a float rounding short of the wall's first cell).
    assert bev["stereo_truedisp_truelabels"]["miou_own_world"] > 0.85
    # Lidar range noise (2 cm) puts about half the wall returns a cell short of the wall.
    assert bev["lidar"]["miou_own_world"] > 0.6
    # Both maps observe the camera's view (the lidar's 360 degrees are cut to image_2's).
    assert bev["lidar"]["cells_per_frame"] > 300 and bev["stereo_sgbm_seg"]["cells_per_frame"] > 300
    # No voxels in this sequence: no voxel scores.
    assert "miou_own_voxel" not in bev["lidar"]


def test_cli_writes_results_and_table(data, tmp_path, capsys):
    root, _ = data
    torch.manual_seed(0)
    ckpt = tmp_path / "seg.pth"
    torch.save({"model_state": build_deeplabv3plus("mobilenet", 20, 16).state_dict()}, ckpt)
    out = tmp_path / "eval"
    assert main(["eval-stereo", "--data", str(root), "--segmenter", str(ckpt), "--out", str(out),
                 "--threads", "1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| sgbm |" in printed and "lidar: scan + true point labels" in printed
    result = json.loads((out / "results.json").read_text())
    assert result["sequences"] == ["10"] and result["n_frames"] == 1
    assert (out / "results.md").read_text().count("|") > 20
    assert main(["eval-stereo", "--data", str(root), "--sequences", "05",
                 "--segmenter", str(ckpt)]) == 2
    assert "05" in capsys.readouterr().err


def test_frames_need_every_stereo_file(data, tmp_path):
    root, _ = data
    assert len(stereo_frames(root, ["10"])) == 1
    empty = tmp_path / "sequences" / "10"
    (empty / "image_2").mkdir(parents=True)
    with pytest.raises(ValueError, match="no frame"):
        stereo_frames(tmp_path, ["10"])


def test_geometry_maps_are_scored_beside_the_label_maps(data):
    from perception.geometry import GeometryConfig

    root, true_px = data
    ev = evaluate_stereo(root, ["10"], lambda rgb: true_px, sgbm=SgbmConfig(num_disparities=48),
                         progress=False, geometry=GeometryConfig())
    bev = ev.to_dict()["bev"]
    assert {"stereo_sgbm_seg_geometry", "stereo_sgbm_truelabels_geometry"} <= set(bev)
    geo, plain = bev["stereo_sgbm_truelabels_geometry"], bev["stereo_sgbm_truelabels"]
    # Geometry changes classes, never which cells are observed.
    assert geo["cells_per_frame"] == plain["cells_per_frame"]
    assert "geometry decides" in geo["label"]
    assert geo["miou_own_world"] > 0.5
