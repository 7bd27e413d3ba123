"""The shared stages sensor input -> SemanticPoints -> Bev (perception/pipeline.py)."""

from __future__ import annotations

import numpy as np
import pytest

from perception import pipeline
from perception.bev import scan_to_bev
from perception.grid import DEFAULT_GRID
from perception.labels import raw_to_train
from perception.segmentation import segmenter as segmenter_mod
from perception.stereo.points import disparity_to_points
from perception.stereo.sgbm import SgbmConfig
from perception.synth.lidar import MeshScene
from perception.synth.stereo import StereoConfig, kitti_calib, render_stereo
from tests.perception.synth.toyworld import Part, toy_mesh

CAM = StereoConfig(width=400, height=120, fx=360.0, fy=360.0, cx=200.0, cy=60.0,
                   p1_tx=-360.0 * 0.537, p2_tx=360.0 * 0.0622, p3_tx=-360.0 * 0.4706)
SGBM = SgbmConfig(num_disparities=48)
WALL_X = 22.0  # world x of a 6 m wide building front, facing the car


@pytest.fixture(scope="module")
def scene_frame():
    mesh = toy_mesh([
        Part((-100.0, -100.0, 0.0), (100.0, 100.0, 0.0), 40, albedo=(0.7, 0.7, 0.7)),  # road
        Part((WALL_X, -3.0, 0.0), (WALL_X + 2.0, 3.0, 3.0), 50, albedo=(0.6, 0.5, 0.4)),
    ])
    pose = np.eye(4)
    pose[2, 3] = 1.73  # the lidar above the road, the camera 1.65 m
    calib = kitti_calib(CAM)
    frame = render_stereo(MeshScene(mesh), pose, CAM, np.random.default_rng(0), calib)
    return frame, calib


def test_stereo_pair_to_bev_sees_the_plane_and_the_wall(scene_frame):
    frame, calib = scene_frame
    labels = raw_to_train(frame.semantic)
    pts = pipeline.stereo_to_points(frame.left, frame.right, calib, disparity=SGBM,
                                    labels=labels)
    assert pts.xyz.dtype == np.float32 and pts.train.dtype == np.uint8 and len(pts) > 5000
    road = pts.train == 9
    # Road points lie on the road plane, 1.73 m below the lidar; none beyond 35 m depth.
    assert np.median(np.abs(pts.xyz[road, 2] + 1.73)) < 0.05
    assert pts.xyz[:, 0].max() < 35.5
    bev = pipeline.points_to_bev_map(pts, calib, CAM.image_size, DEFAULT_GRID)
    assert bev.classes.shape == DEFAULT_GRID.shape
    observed = bev.classes > 0
    rows, cols = np.nonzero(observed)
    x, y = DEFAULT_GRID.cell_to_xy(rows, cols)
    # Observed cells lie where the plane is visible: from the bottom image row (~9.9 m ahead)
    # to the 35 m stereo depth limit, inside the camera's horizontal field of view.
    assert observed.sum() > 300
    assert x.min() > 8.0 and x.max() < 36.0
    assert np.all(np.abs(y) <= x * (CAM.width / 2) / CAM.fx + 1.0)
    assert set(np.unique(bev.classes[observed])) <= {9, 13}
    # The wall front is seen as building in the cells at x ~ 22 m (within the ~0.5 m depth
    # error of SGBM at that range), |y| < 3 m: a line of building cells across ~30 rows.
    r0, c0 = (int(v) for v in DEFAULT_GRID.xy_to_cell(np.array(WALL_X), np.array(0.0)))
    wall = bev.classes[r0 - 14:r0 + 14, c0 - 4:c0 + 2] == 13
    assert wall.any(axis=1).mean() > 0.9
    assert (bev.classes == 13).sum() <= wall.sum() + 5
    # The wall hides the road right behind it.
    behind = (x > WALL_X + 3.0) & (np.abs(y) < 1.0)
    assert not behind.any()
    r1, c1 = DEFAULT_GRID.xy_to_cell(np.array(30.0), np.array(0.0))
    assert bev.classes[int(r1), int(c1)] == 0
    # Unknown cells inside the hull (beside and behind the wall's shadow) are to inpaint.
    assert bev.mask.any() and not (bev.mask & observed).any()
    # stereo_to_bev is the same two stages.
    again = pipeline.stereo_to_bev(frame.left, frame.right, calib, disparity=SGBM, labels=labels)
    np.testing.assert_array_equal(again.classes, bev.classes)
    np.testing.assert_array_equal(again.mask, bev.mask)


def test_disparity_and_label_sources_are_interchangeable(scene_frame):
    frame, calib = scene_frame
    labels = raw_to_train(frame.semantic)
    disp = pipeline.stereo_disparity(frame.left, frame.right, SGBM)
    by_array = pipeline.stereo_to_points(frame.left, frame.right, calib, disparity=disp,
                                         labels=labels)
    calls = []

    def matcher(left, right):
        calls.append(left.shape)
        return disp

    def seg(rgb):
        return labels

    by_callables = pipeline.stereo_to_points(frame.left, frame.right, calib, disparity=matcher,
                                             labels=seg)
    assert calls == [frame.left.shape]
    np.testing.assert_array_equal(by_array.xyz, by_callables.xyz)
    np.testing.assert_array_equal(by_array.train, by_callables.train)
    # Sky pixels (label 0) give no points.
    xyz, idx = disparity_to_points(disp, calib)
    assert len(by_array) == int((labels.reshape(-1)[idx] > 0).sum())
    with pytest.raises(ValueError, match="labels have shape"):
        pipeline.stereo_to_points(frame.left, frame.right, calib, disparity=disp,
                                  labels=labels[:10])
    with pytest.raises(ValueError, match="disparity must be"):
        pipeline.stereo_disparity(frame.left, frame.right, "census")
    with pytest.raises(ValueError, match="differ in size"):
        pipeline.stereo_disparity(frame.left, frame.right[:, :-1], SGBM)


def test_fusion_labels_points_by_the_pixel_they_project_to():
    calib = kitti_calib()  # 1242 x 375
    h, w = 375, 1242
    lab = np.zeros((h, w), np.uint8)
    lab[:, : w // 2] = 9  # road on the left half of the image
    lab[:, w // 2:] = 13  # building on the right half
    lab[100:110, 300:310] = 1  # a car patch
    lab[200, 900] = 18  # one pole pixel

    def velo_point(u: float, v: float, z: float) -> np.ndarray:
        """The velodyne point seen at image_2 pixel (u, v) at depth z (inverts P2 . Tr)."""
        k, p = calib.P2[:, :3], calib.P2[:, 3]
        cam0 = np.linalg.solve(k, z * np.array([u, v, 1.0]) - p)
        return calib.cam0_to_velo(cam0[None])[0]

    pts = np.stack([
        velo_point(305, 105, 12.0),  # inside the car patch
        velo_point(900, 200, 30.0),  # the pole pixel
        velo_point(900.4, 199.6, 8.0),  # rounds to the same pixel centre
        velo_point(900.6, 200, 8.0),  # rounds to the next pixel: building
        velo_point(100, 300, 5.0),  # road half
        velo_point(-2.0, 100, 10.0),  # left of the image
        velo_point(600, 400.0, 10.0),  # below the image
    ])
    behind = np.array([[-10.0, 0.0, 0.0]])  # behind the car: projects, but depth < 0
    pts = np.vstack([pts, behind])
    pts4 = np.hstack([pts, np.full((len(pts), 1), 0.3)])  # remission column is ignored
    fused = pipeline.fuse_lidar_with_image(pts4, lab, calib)
    np.testing.assert_array_equal(fused, [1, 18, 18, 13, 9, 0, 0, 0])
    assert fused.dtype == np.uint8
    with pytest.raises(ValueError, match="image labels"):
        pipeline.fuse_lidar_with_image(pts, lab[None], calib)


def test_lidar_points_give_the_same_bev_as_scan_to_bev():
    rng = np.random.default_rng(0)
    calib = kitti_calib()
    scan = np.column_stack([rng.uniform(0, 50, 4000), rng.uniform(-25, 25, 4000),
                            rng.uniform(-1.8, 0.5, 4000), rng.uniform(0, 1, 4000)])
    train = rng.integers(0, 20, 4000).astype(np.uint8)
    sem = pipeline.lidar_to_points(scan.astype(np.float32), train)
    assert sem.xyz.shape == (4000, 3)
    bev = pipeline.points_to_bev_map(sem, calib, (1242, 375))
    ref = scan_to_bev(scan, train, calib, (1242, 375))
    np.testing.assert_array_equal(bev.classes, ref.classes)
    np.testing.assert_array_equal(bev.mask, ref.mask)
    with pytest.raises(ValueError, match="train labels"):
        pipeline.lidar_to_points(scan, train[:-1])
    with pytest.raises(ValueError, match="train ids"):
        pipeline.SemanticPoints(scan[:, :3], np.full(4000, 25))


def test_default_segmenter_missing_is_a_clear_error(tmp_path, monkeypatch, scene_frame):
    frame, calib = scene_frame
    missing = tmp_path / "weights" / "segmenter.pt"
    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(missing.parent))
    segmenter_mod._default_cached.cache_clear()
    try:
        with pytest.raises(FileNotFoundError, match="segmenter.pt.*not found"):
            segmenter_mod.default_segmenter()
        # labels=None means the default segmenter: the same error, from the pipeline.
        with pytest.raises(FileNotFoundError, match=str(missing)):
            pipeline.stereo_to_points(frame.left, frame.right, calib, disparity=SGBM)
    finally:
        segmenter_mod._default_cached.cache_clear()
