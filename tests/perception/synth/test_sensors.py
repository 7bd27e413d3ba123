"""Sensor geometry of the synthetic lidar, stereo rig and voxel ground truth (toy worlds)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from perception.bev import camera_fov_mask
from perception.io.voxels import VOXEL_SHAPE
from perception.synth.lidar import (
    LidarConfig,
    MeshScene,
    beam_elevations_deg,
    ray_directions,
    simulate_scan,
)
from perception.synth.stereo import StereoConfig, camera_centre_cam0, kitti_calib, render_stereo
from perception.synth.voxels import (
    VoxelGTConfig,
    accumulate_labels,
    hidden_from,
    scan_occupancy,
    to_world_scan,
    voxel_ground_truth,
    window_frames,
)
from tests.perception.synth.toyworld import Part, ToyWorld, flat_world, toy_mesh

H = 1.73
QUIET = LidarConfig(
    range_noise_m=0.0, dropout=0.0, grazing_dropout=0.0, roughness=False, azimuth_steps=512
)


def pose_at(x: float = 0.0, y: float = 0.0, z: float = H, yaw: float = 0.0) -> np.ndarray:
    p = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    p[:2, :2] = [[c, -s], [s, c]]
    p[:3, 3] = (x, y, z)
    return p


@pytest.fixture(scope="module")
def flat_scene() -> MeshScene:
    return MeshScene(flat_world())


@pytest.fixture(scope="module")
def toy() -> ToyWorld:
    return ToyWorld()


@pytest.fixture(scope="module")
def toy_scene(toy: ToyWorld) -> MeshScene:
    return MeshScene(toy.mesh)


# ---------------------------------------------------------------------------------- lidar
@pytest.mark.parametrize("layout", ["two_block", "even"])
def test_beam_elevations_span_the_hdl64_fov(layout: str) -> None:
    cfg = LidarConfig(beam_layout=layout)
    el = beam_elevations_deg(cfg)
    assert el.shape == (64,)
    assert el.min() >= -24.8 and el.max() <= 2.0
    assert el.max() > 1.9 and el.min() < -24.2
    assert np.all(np.diff(el) < 0)  # beam 0 highest, strictly decreasing
    gaps = -np.diff(el)
    assert gaps.min() > 0.2 and gaps.max() < 0.65
    # fixed per unit: the same seed gives the same offsets, another seed other offsets
    np.testing.assert_array_equal(el, beam_elevations_deg(cfg))
    assert not np.array_equal(el, beam_elevations_deg(dataclasses.replace(cfg, beam_seed=7)))


def test_ray_directions_azimuth_step_and_order() -> None:
    cfg = LidarConfig(azimuth_steps=2048)
    d = ray_directions(cfg).reshape(64, 2048, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    az = np.unwrap(np.arctan2(d[0, :, 1], d[0, :, 0]))
    np.testing.assert_allclose(np.abs(np.diff(np.rad2deg(az))), 360 / 2048, atol=1e-4)
    assert cfg.azimuth_step_deg == pytest.approx(0.17578125)
    el = np.rad2deg(np.arcsin(d[:, 0, 2]))
    np.testing.assert_allclose(el, beam_elevations_deg(cfg), atol=1e-4)


def test_flat_ground_returns_lie_on_the_ring_radii(flat_scene: MeshScene) -> None:
    scan = simulate_scan(flat_scene, pose_at(3.0, -2.0, yaw=0.7), QUIET, np.random.default_rng(0))
    el = beam_elevations_deg(QUIET)
    xyz = scan.points[:, :3]
    np.testing.assert_allclose(xyz[:, 2], -H, atol=1e-3)  # all on the road, 1.73 m down
    radius = np.hypot(xyz[:, 0], xyz[:, 1])
    expected = H / np.tan(np.deg2rad(-el[scan.beam]))
    np.testing.assert_allclose(radius, expected, rtol=1e-3)
    # the lowest beam's ring (~3.7-3.8 m) and several far rings are all present
    rings = {int(b) for b in np.unique(scan.beam)}
    assert 63 in rings and all(el[b] < 0 for b in rings)
    assert abs(np.median(radius[scan.beam == 63]) - H / np.tan(np.deg2rad(-el[63]))) < 0.01
    # a full ring: every azimuth of a low beam returns on bright flat ground
    assert (scan.beam == 40).sum() == QUIET.azimuth_steps


def test_ranges_noise_dropout_and_dark_surfaces(flat_scene: MeshScene) -> None:
    cfg = LidarConfig(azimuth_steps=512, roughness=False)
    scan = simulate_scan(flat_scene, pose_at(), cfg, np.random.default_rng(1))
    r = np.linalg.norm(scan.points[:, :3], axis=1)
    assert r.min() >= cfg.min_range_m and r.max() <= cfg.max_range_m + 0.2
    rem = scan.points[:, 3]
    assert rem.min() >= 0 and rem.max() <= 1 and rem.std() > 0
    # range noise: measured minus true range along each ray, sigma ~ 2 cm
    el = np.deg2rad(beam_elevations_deg(cfg))[scan.beam]
    true_r = H / np.sin(-el)
    err = r - true_r
    assert 0.015 < err.std() < 0.025 and abs(err.mean()) < 0.005
    # dropout: the near rings (steep incidence) lose about cfg.dropout of their rays
    near = (scan.beam >= 48).sum() / (16 * cfg.azimuth_steps)
    assert 1 - cfg.dropout - 0.02 < near < 1 - cfg.dropout + 0.02
    # grazing rings lose more
    table = beam_elevations_deg(cfg)
    far_rings = [b for b in range(64) if -4.0 < table[b] < -2.0]
    far = np.mean([(scan.beam == b).sum() / cfg.azimuth_steps for b in far_rings])
    assert far < near - 0.05
    # dark ground reaches less far than bright ground
    dark = simulate_scan(
        MeshScene(flat_world(albedo=0.05)), pose_at(), QUIET, np.random.default_rng(1)
    )
    bright = simulate_scan(flat_scene, pose_at(), QUIET, np.random.default_rng(1))
    r_dark = np.linalg.norm(dark.points[:, :3], axis=1).max()
    r_bright = np.linalg.norm(bright.points[:, :3], axis=1).max()
    assert r_dark < 0.8 * r_bright
    assert 25 < r_dark < 60


def test_rough_surfaces_smear_grazing_rings() -> None:
    cfg = LidarConfig(azimuth_steps=512, range_noise_m=0.0, dropout=0.0, grazing_dropout=0.0)
    el = beam_elevations_deg(cfg)
    spread = {}
    for raw in (40, 72):  # smooth road vs rough grass
        scan = simulate_scan(
            MeshScene(flat_world(raw=raw)), pose_at(), cfg, np.random.default_rng(2)
        )
        r = np.hypot(scan.points[:, 0], scan.points[:, 1])
        ring = scan.beam == 20  # about -4.7 deg: a grazing ring ~21 m out
        spread[raw] = (r[ring] - H / np.tan(np.deg2rad(-el[20]))).std()
    # sigma_h / sin(4.7 deg): ~6 cm on road, ~0.5 m on grass
    assert spread[40] < 0.1 < 0.3 < spread[72] < 0.8


def test_labels_carry_class_and_instance(toy_scene: MeshScene, toy: ToyWorld) -> None:
    scan = simulate_scan(
        toy_scene, toy.drive(1, np.random.default_rng(0))[0], QUIET, np.random.default_rng(0)
    )
    sem, inst = scan.labels & 0xFFFF, scan.labels >> 16
    assert set(np.unique(sem)) <= {10, 40, 48, 50, 72}
    assert {10, 40, 50} <= set(np.unique(sem))
    assert np.all(inst[sem != 10] == 0) and np.all(inst[sem == 10] > 0)
    assert scan.labels.dtype == np.uint32 and scan.points.dtype == np.float32
    # a car point lies inside a car box (the label belongs to the surface that was hit)
    car = scan.points[sem == 10, :3]
    pose = toy.drive(1, np.random.default_rng(0))[0]
    world = car @ pose[:3, :3].T + pose[:3, 3]
    boxes = [p for p in toy.parts if p.raw == 10]
    inside = np.zeros(len(world), bool)
    for b in boxes:
        inside |= np.all((world >= np.array(b.lo) - 0.1) & (world <= np.array(b.hi) + 0.1), axis=1)
    assert inside.all()


def test_scan_is_deterministic_for_a_generator(toy_scene: MeshScene) -> None:
    cfg = LidarConfig(azimuth_steps=256)
    a = simulate_scan(toy_scene, pose_at(), cfg, np.random.default_rng(5))
    b = simulate_scan(toy_scene, pose_at(), cfg, np.random.default_rng(5))
    c = simulate_scan(toy_scene, pose_at(), cfg, np.random.default_rng(6))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(a.points[:100], c.points[:100])


# ---------------------------------------------------------------------------------- stereo
SMALL_CAM = StereoConfig(width=400, height=120, fx=360.0, fy=360.0, cx=200.0, cy=60.0,
                         p1_tx=-360.0 * 0.537, p2_tx=360.0 * 0.0622, p3_tx=-360.0 * 0.4706)  # fmt: skip


def test_calib_is_the_kitti_seq03_rig() -> None:
    calib = kitti_calib()
    assert calib.P2[0, 0] == 721.5377 and calib.P2[1, 1] == 721.5377
    assert calib.principal_point == (609.5593, 172.854)
    assert (
        calib.P2[0, 3] == 44.85728 and calib.P3[0, 3] == -339.5242 and calib.P1[0, 3] == -387.5744
    )
    assert calib.baseline == pytest.approx(0.5327, abs=1e-4)
    np.testing.assert_array_equal(calib.Tr[:, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    # camera 0.27 m ahead of and 0.08 m below the lidar: 1.65 m above the road
    c0 = calib.cam0_to_velo(np.zeros((1, 3)))[0]
    np.testing.assert_allclose(c0, [0.27, 0.0, -0.08], atol=1e-12)
    assert H + c0[2] == pytest.approx(1.65)
    # cam2 6.2 cm left of cam0, cam3 0.47 m right (camera x points right)
    assert camera_centre_cam0(calib, 2)[0] == pytest.approx(-0.06217, abs=1e-4)
    assert camera_centre_cam0(calib, 3)[0] == pytest.approx(0.47055, abs=1e-4)


def test_disparity_of_a_fronto_parallel_wall_is_fB_over_Z() -> None:
    wall_x = 12.0  # velodyne x of a wall facing the car
    mesh = toy_mesh(
        [Part((wall_x, -40.0, -5.0), (wall_x + 1.0, 40.0, 20.0), 50, albedo=(0.6, 0.5, 0.4))]
    )
    scene = MeshScene(mesh)
    calib = kitti_calib(SMALL_CAM)
    frame = render_stereo(scene, pose_at(), SMALL_CAM, np.random.default_rng(0), calib)
    z = wall_x - 0.27  # cam0 (and cam2) depth of the wall
    valid = frame.disparity > 0
    assert valid.all()  # the wall fills the view
    np.testing.assert_allclose(frame.depth, z, rtol=1e-5)
    np.testing.assert_allclose(frame.disparity, calib.focal * calib.baseline / z, rtol=1e-5)
    assert np.all(frame.semantic == 50)
    # the texture is consistent between the views: block matching finds the same disparity
    gl = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(frame.right, cv2.COLOR_RGB2GRAY)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=7)
    d = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    core = d[20:-20, 80:-20]
    assert np.median(core[core > 0]) == pytest.approx(calib.focal * calib.baseline / z, abs=0.5)


def test_ground_depth_horizon_and_fov(flat_scene: MeshScene) -> None:
    calib = kitti_calib(SMALL_CAM)
    frame = render_stereo(flat_scene, pose_at(), SMALL_CAM, np.random.default_rng(0), calib)
    v = np.arange(SMALL_CAM.height)
    below = v > SMALL_CAM.cy + 5  # rows that see the (400 m wide) ground plane
    # rows below the horizon see the road at Z = 1.65 fy / (v - cy); rows above see sky
    expected = 1.65 * SMALL_CAM.fy / (v[below] - SMALL_CAM.cy)
    np.testing.assert_allclose(
        frame.depth[below], np.broadcast_to(expected[:, None], frame.depth[below].shape), rtol=1e-4
    )
    assert np.all(frame.semantic[below] == 40)
    assert np.all(frame.semantic[v < SMALL_CAM.cy - 0.5] == 0)
    assert np.all(frame.disparity[v < SMALL_CAM.cy - 0.5] == 0)
    sky = frame.left[v < SMALL_CAM.cy - 0.5]
    assert sky[..., 2].mean() > sky[..., 0].mean()  # blue sky
    # lidar points inside the camera FOV land on pixels whose rendered depth matches theirs
    scan = simulate_scan(flat_scene, pose_at(), QUIET, np.random.default_rng(0))
    fov = camera_fov_mask(scan.points[:, :3], calib, SMALL_CAM.image_size)
    assert 0 < fov.sum() < 0.5 * len(fov)
    uv, depth = calib.project(scan.points[fov, :3], cam=2)
    u, vv = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (u < SMALL_CAM.width) & (vv < SMALL_CAM.height)
    rel = np.abs(frame.depth[vv[ok], u[ok]] - depth[ok]) / depth[ok]
    assert np.median(rel) < 0.02
    # horizontal field of view of the full-size rig: ~81.5 degrees
    full = StereoConfig()
    fov_deg = np.rad2deg(np.arctan(full.cx / full.fx) + np.arctan((full.width - full.cx) / full.fx))
    assert 80 < fov_deg < 83


# ---------------------------------------------------------------------------------- voxels
def test_majority_label_and_tie_rule() -> None:
    pts = np.array([[10.05, 0.05, 0.05]] * 3 + [[10.1, 0.1, 0.1]] * 2 + [[20.05, 0.05, 0.05]] * 2
                   + [[20.1, 0.1, 0.1]] * 2, np.float32)  # fmt: skip
    labels = np.array([50, 50, 50, 70, 70, 72, 72, 48, 48], np.uint32) | (np.uint32(3) << 16)
    ws = to_world_scan(pts, labels, np.eye(4), VoxelGTConfig())
    lab = accumulate_labels([ws], np.eye(4))
    i1, j1, k1 = 50, 128, 10
    assert lab[i1, j1, k1] == 50  # 3 building vs 2 vegetation
    assert lab[100, j1, k1] == 48  # tie 2:2 -> the lower raw id (sidewalk 48 < terrain 72)
    assert (lab > 0).sum() == 2
    # a small capacity forces the grow-and-redo path: same answer
    np.testing.assert_array_equal(accumulate_labels([ws], np.eye(4), capacity=1), lab)


def test_hidden_from_a_wall() -> None:
    occ = np.zeros(VOXEL_SHAPE, bool)
    occ[40, 100:156, 0:32] = True  # a wall across the view, 8 m ahead
    sensor = np.array([0.0, 128.0, 10.0])
    q = np.array([[60, 128, 12], [20, 128, 12], [60, 200, 12], [60, 128, 31]])
    np.testing.assert_array_equal(hidden_from(occ, q, sensor), [True, False, False, True])
    # seen from beside the wall's end, the voxel behind it is visible
    np.testing.assert_array_equal(hidden_from(occ, q[:1], np.array([60.0, 200.0, 10.0])), [False])


def test_voxel_ground_truth_aligns_with_the_scan(toy: ToyWorld, toy_scene: MeshScene) -> None:
    cfg = LidarConfig(azimuth_steps=512)
    vcfg = VoxelGTConfig(window_m=30.0)
    poses = toy.drive(60, np.random.default_rng(0), speed_mps=8.0)
    scans = [
        simulate_scan(toy_scene, p, cfg, np.random.default_rng(i)) for i, p in enumerate(poses)
    ]
    f = 20
    frames = window_frames(poses[:, :3, 3], f, vcfg)
    assert frames.min() < f < frames.max() and np.ptp(poses[frames, 0, 3]) <= 60.0 + 1e-9
    world = [to_world_scan(scans[j].points, scans[j].labels, poses[j], vcfg) for j in frames]
    gt = voxel_ground_truth(scans[f].points, poses[f], world, vcfg)
    occupied = gt.label > 0
    # the current scan's points (range-limited as the voxelizer does) land in occupied voxels,
    # and nearly always in one carrying their own label
    pts = scans[f].points
    r = np.linalg.norm(pts[:, :3], axis=1)
    pts, lab = pts[(r >= 2.5) & (r <= 70)], scans[f].labels[(r >= 2.5) & (r <= 70)] & 0xFFFF
    ijk = np.floor((pts[:, :3] - np.array([0.0, -25.6, -2.0])) / 0.2).astype(int)
    inside = np.all((ijk >= 0) & (ijk < VOXEL_SHAPE), axis=1)
    ijk, lab = ijk[inside], lab[inside]
    assert len(ijk) > 2000
    assert occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()
    same = gt.label[ijk[:, 0], ijk[:, 1], ijk[:, 2]] == lab
    assert same.mean() > 0.97
    # .bin is the current scan's occupancy, a subset of the accumulated occupancy
    np.testing.assert_array_equal(gt.bin, scan_occupancy(scans[f].points))
    assert gt.bin.sum() < occupied.sum() and not (gt.bin & ~occupied).any()
    # masks: occupied voxels are occluded and never invalid
    assert gt.occluded[occupied].all() and not gt.invalid[occupied].any()
    # the road underneath (slice k = 0 under the road ahead) is hidden from every sensor
    assert gt.invalid[50:150, 120:136, 0].mean() > 0.95
    # open air above the road ahead is visible
    assert (
        not gt.occluded[20:100, 125:131, 12:20].any()
        and not gt.invalid[20:100, 125:131, 12:20].any()
    )
    # the inside of a building beside the road is never seen: invalid (below sensor height,
    # where the lidar sees the walls; higher up the walls stay unobserved, as in real data)
    inv_pose = np.linalg.inv(poses[f])
    checked = 0
    for b in (p for p in toy.parts if p.raw == 50):
        lo = np.array([b.lo[0] + 1.0, b.lo[1] + 1.0, 0.3])
        hi = np.array([b.hi[0] - 1.0, b.hi[1] - 1.0, 1.5])
        grid = np.stack(
            np.meshgrid(*[np.arange(a, c, 0.4) for a, c in zip(lo, hi, strict=True)]), -1
        )
        pv = grid.reshape(-1, 3) @ inv_pose[:3, :3].T + inv_pose[:3, 3]
        q = np.floor((pv - np.array([0.0, -25.6, -2.0])) / 0.2).astype(int)
        q = q[np.all((q >= 0) & (q < VOXEL_SHAPE), axis=1)]
        if len(q) > 50:
            checked += 1
            assert gt.invalid[q[:, 0], q[:, 1], q[:, 2]].mean() > 0.95
    assert checked >= 1


def test_porous_foliage_returns_from_inside_the_crown() -> None:
    """A hedge (raw 70) 6-9 m ahead, 3 m deep: solid, its points lie on the near face; porous,
    they spread into the hedge (mean depth ~ the setting) and never beyond its far face, and
    every other return stays where it was."""
    hedge = Part((6.0, -5.0, 0.0), (9.0, 5.0, 2.5), 70)
    ground = Part((-50.0, -50.0, 0.0), (50.0, 50.0, 0.0), 40)
    scene = MeshScene(toy_mesh([ground, hedge]))
    cfg = dataclasses.replace(QUIET, range_noise_m=0.02)  # noise on: the draws must line up
    solid = simulate_scan(scene, pose_at(), cfg, np.random.default_rng(3))
    porous = simulate_scan(scene, pose_at(), dataclasses.replace(cfg, porous_vegetation_m=1.0),
                           np.random.default_rng(3))
    ground_s, ground_p = (solid.labels & 0xFFFF) == 40, (porous.labels & 0xFFFF) == 40
    np.testing.assert_array_equal(solid.points[ground_s], porous.points[ground_p])

    def hedge_x(scan):  # noqa: ANN001, ANN202
        sem = scan.labels & 0xFFFF
        return scan.points[sem == 70, 0]

    xs, xp = hedge_x(solid), hedge_x(porous)
    assert len(xs) == len(xp) > 100
    assert np.all(xs < 6.0 + 0.1) and np.median(xs) > 5.95  # the near face (x = 6 m)
    assert np.all((xp > 6.0 - 0.1) & (xp < 9.0 + 0.1))  # inside the hedge, never past it
    assert 0.4 < np.mean(xp - 6.0) < 1.1  # ~1 m mean depth (clipped at the far face)
    with pytest.raises(ValueError, match="porous"):
        LidarConfig(porous_vegetation_m=-1.0)
