"""Geometry decides obstacles (perception/geometry.py) on synthetic clouds built here."""

from __future__ import annotations

import numpy as np
import pytest

from perception.bev import points_to_bev, scan_to_bev
from perception.geometry import (
    FREE,
    OBSTACLE,
    STEREO_DEFAULT_GEOMETRY,
    UNKNOWN,
    GeometryConfig,
    apply_geometry,
    clean_points,
    estimate_ground,
    height_above_ground,
)
from perception.grid import DEFAULT_GRID
from perception.labels import OBSTACLE_TRAIN
from perception.pipeline import SemanticPoints, points_to_bev_map, points_to_bev_map_with_geometry
from perception.synth.stereo import kitti_calib

GROUND_Z = -1.73  # velodyne z of flat ground (KITTI lidar mount)
ROAD, SIDEWALK, CAR, BUILDING, VEGETATION, POLE = 9, 11, 1, 13, 15, 18
BOX = (10.0, 12.0, -1.0, 1.0)  # x0, x1, y0, y1 metres: a 2 m x 2 m box, 1 m tall


def ground_cloud(ground_z, step: float = 0.1, x=(3.0, 40.0), y=(-15.0, 15.0), noise=0.01,
                 seed: int = 0) -> np.ndarray:
    """A regular (N, 3) sampling of the ground z = ground_z(x, y), with small height noise;
    samples sit half a step off the cell borders so float32 rounding keeps them in their cell."""
    gx, gy = np.meshgrid(np.arange(x[0] + step / 2, x[1], step),
                         np.arange(y[0] + step / 2, y[1], step))
    gx, gy = gx.ravel(), gy.ravel()
    rng = np.random.default_rng(seed)
    return np.stack([gx, gy, ground_z(gx, gy) + rng.normal(0, noise, gx.size)], 1)


def flat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.full_like(x, GROUND_Z)


def box_cloud(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float,
              step: float = 0.05) -> np.ndarray:
    """Points on the top and the four sides of an axis-aligned box (metres)."""
    xs, ys, zs = np.arange(x0, x1, step), np.arange(y0, y1, step), np.arange(z0, z1, step)
    top = np.stack(np.meshgrid(xs, ys, [z1]), -1).reshape(-1, 3)
    sx = np.stack(np.meshgrid([x0, x1 - 1e-3], ys, zs), -1).reshape(-1, 3)
    sy = np.stack(np.meshgrid(xs, [y0, y1 - 1e-3], zs), -1).reshape(-1, 3)
    return np.concatenate([top, sx, sy])


def footprint(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """(H, W) bool: cells of the default grid whose centre lies inside the rectangle."""
    xc, yc = DEFAULT_GRID.cell_to_xy(*np.indices(DEFAULT_GRID.shape))
    return (xc > x0) & (xc < x1) & (yc > y0) & (yc < y1)


def run(xyz: np.ndarray, train: np.ndarray, config: GeometryConfig = GeometryConfig()):
    return apply_geometry(xyz, train, points_to_bev(xyz, train), DEFAULT_GRID, config)


def test_box_on_flat_ground_is_an_obstacle_and_the_rest_is_free():
    ground = ground_cloud(flat)
    box = box_cloud(*BOX, GROUND_Z, GROUND_Z + 1.0)
    xyz = np.concatenate([ground, box])
    train = np.r_[np.full(len(ground), ROAD), np.full(len(box), CAR)].astype(np.uint8)
    res = run(xyz, train)
    inside = footprint(*BOX)
    near_box = footprint(BOX[0] - 0.2, BOX[1] + 0.2, BOX[2] - 0.2, BOX[3] + 0.2)
    assert (res.state[inside] == OBSTACLE).all()
    assert not (res.state[~near_box] == OBSTACLE).any()
    observed = footprint(3.0, 40.0, -15.0, 15.0)
    assert (res.state[observed & ~near_box] == FREE).all()
    assert (res.state[~footprint(2.8, 40.2, -15.2, 15.2)] == UNKNOWN).all()
    np.testing.assert_allclose(res.height[inside], 1.0, atol=0.05)
    assert res.conflicts.total == 0
    assert res.ground.fitted.any()
    # The ground heights of the flat floor come out near zero everywhere.
    assert np.abs(height_above_ground(ground, res.ground)).max() < 0.06


def test_five_percent_grade_and_a_curb_step_are_not_obstacles():
    def sloped_with_curb(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return GROUND_Z + 0.05 * x + np.where(y > 5.12, 0.15, 0.0)  # sidewalk 15 cm up

    ground = ground_cloud(sloped_with_curb)
    # The curb face: a 15 cm wall along y = 5.12 between road and sidewalk.
    cx = np.arange(3.0, 40.0, 0.05)
    face = np.stack([np.repeat(cx, 4), np.full(cx.size * 4, 5.12),
                     np.repeat(GROUND_Z + 0.05 * cx, 4) + np.tile([0.0, 0.05, 0.1, 0.15],
                                                                    cx.size)], 1)
    xyz = np.concatenate([ground, face])
    train = np.full(len(xyz), ROAD, np.uint8)
    res = run(xyz, train)
    assert not (res.state == OBSTACLE).any()
    assert (res.state[footprint(3.0, 40.0, -15.0, 15.0)] == FREE).all()


def test_piecewise_slope_needs_tiles_a_single_plane_would_see_obstacles():
    # Flat up to x = 20.48 (a tile border), then a 12 % ramp: 2.4 m higher at the far end.
    def ramp(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return GROUND_Z + 0.12 * np.clip(x - 20.48, 0.0, None)

    xyz = ground_cloud(ramp)
    train = np.full(len(xyz), ROAD, np.uint8)
    assert not (run(xyz, train).state == OBSTACLE).any()
    one_plane = GeometryConfig(tile_size_m=1000.0)
    assert (run(xyz, train, one_plane).state == OBSTACLE).sum() > 1000


def test_steep_tile_plane_is_rejected_for_the_global_plane():
    # A wall filling one tile (x in [30.72, 40.96)) with no ground under it: its RANSAC plane
    # is vertical, so that tile falls back to the global (flat) plane and the wall stands.
    ground = ground_cloud(flat, x=(3.0, 30.0))
    wall = box_cloud(34.0, 34.2, -5.0, 5.0, GROUND_Z, GROUND_Z + 1.5)
    xyz = np.concatenate([ground, wall])
    train = np.r_[np.full(len(ground), ROAD), np.full(len(wall), BUILDING)].astype(np.uint8)
    res = run(xyz, train)
    iy, ix = res.ground.tile_of(np.array([35.0]), np.array([0.0]))
    assert not res.ground.fitted[iy[0], ix[0]]
    np.testing.assert_allclose(res.ground.ground_z(np.array([35.0]), np.array([0.0])),
                               GROUND_Z, atol=0.05)
    assert (res.state[footprint(34.0, 34.2, -4.8, 4.8)] == OBSTACLE).all()


def test_overhang_above_robot_height_is_not_an_obstacle_and_gets_the_road_class():
    ground = ground_cloud(flat)
    # A crown 2.3 m above the road: inside the semantic ceiling (z_max = 1.0 m velodyne,
    # 2.73 m above ground), so the classes call it vegetation; the robot passes under it.
    crown = box_cloud(20.0, 23.0, 2.0, 5.0, GROUND_Z + 2.3, GROUND_Z + 2.5)
    crown = crown[crown[:, 2] >= GROUND_Z + 2.3]
    xyz = np.concatenate([ground, crown])
    train = np.r_[np.full(len(ground), ROAD), np.full(len(crown), VEGETATION)].astype(np.uint8)
    semantic = points_to_bev(xyz, train)
    under = footprint(20.0, 23.0, 2.0, 5.0)
    assert (semantic[under] == VEGETATION).all()
    res = apply_geometry(xyz, train, semantic)
    assert (res.state[under] == FREE).all()
    assert (res.classes[under] == ROAD).all()
    assert res.conflicts.obstacle_to_free == int(under.sum())
    assert res.conflicts.free_to_obstacle == 0


def test_mislabelled_ground_is_corrected_to_free_and_counted():
    ground = ground_cloud(flat)
    # A 2 m x 2 m patch of road labelled "car" (segmentation bleeding onto the road).
    patch = ((ground[:, 0] >= 15.0) & (ground[:, 0] < 17.0) & (ground[:, 1] >= -3.0)
             & (ground[:, 1] < -1.0))
    train = np.where(patch, CAR, ROAD).astype(np.uint8)
    # Beside it, a box labelled road: the classes miss an obstacle, geometry finds it.
    box = box_cloud(*BOX, GROUND_Z, GROUND_Z + 1.0)
    xyz = np.concatenate([ground, box])
    train = np.r_[train, np.full(len(box), ROAD)].astype(np.uint8)
    semantic = points_to_bev(xyz, train)
    res = apply_geometry(xyz, train, semantic)
    bad = semantic == CAR
    assert bad.sum() == 100  # 10 x 10 cells
    assert (res.classes[bad] == ROAD).all()
    assert res.conflicts.obstacle_to_free == 100
    missed = (semantic == ROAD) & (res.state == OBSTACLE)
    assert missed.sum() >= footprint(*BOX).sum()
    assert res.conflicts.free_to_obstacle == int(missed.sum())
    # No obstacle-class point stands in those cells: the documented default class.
    assert (res.classes[missed] == BUILDING).all()
    assert not OBSTACLE_TRAIN[res.classes[res.state == FREE]].any()


def test_free_to_obstacle_takes_the_highest_obstacle_point_class():
    ground = ground_cloud(flat)
    pole = box_cloud(25.0, 25.2, 0.0, 0.2, GROUND_Z, GROUND_Z + 1.8)
    train_pole = np.where(pole[:, 2] > GROUND_Z + 1.2, POLE, ROAD)  # top labelled pole
    xyz = np.concatenate([ground, pole])
    train = np.r_[np.full(len(ground), ROAD), train_pole].astype(np.uint8)
    # A semantic grid that calls the pole cell road (e.g. labels from a coarser source).
    semantic = points_to_bev(xyz, np.full(len(xyz), ROAD, np.uint8))
    res = apply_geometry(xyz, train, semantic)
    cell = footprint(25.0, 25.2, 0.0, 0.2)
    assert cell.sum() == 1
    assert res.classes[cell][0] == POLE
    assert res.conflicts.free_to_obstacle >= 1


def test_clean_points_drops_isolated_points_and_keeps_labels_aligned():
    rng = np.random.default_rng(1)
    left = rng.uniform([10.0, -3.0, -1.7], [12.0, -1.0, -1.2], (4000, 3))
    right = rng.uniform([10.0, 1.0, -1.7], [12.0, 3.0, -1.2], (4000, 3))
    lonely = np.array([[30.0, 10.0, 0.0], [5.0, -12.0, 3.0], [40.0, 0.0, -1.0]])
    xyz = np.concatenate([left, right, lonely])
    train = np.r_[np.full(4000, CAR), np.full(4000, SIDEWALK), [POLE, POLE, POLE]]
    out_xyz, out_train = clean_points(xyz, train.astype(np.uint8),
                                      GeometryConfig(voxel_size_m=0.2))
    assert out_xyz.dtype == np.float32 and out_train.dtype == np.uint8
    assert len(out_xyz) == len(out_train)
    assert 100 < len(out_xyz) < 1000  # down-sampled: about 2 x 10 x 10 x 3 voxels
    assert not (out_train == POLE).any()
    assert (np.linalg.norm(out_xyz[:, None] - lonely[None].astype(np.float32), axis=2)
            > 1.0).all()
    # Every point keeps the label of the cluster it lies in.
    np.testing.assert_array_equal(out_train, np.where(out_xyz[:, 1] < 0, CAR, SIDEWALK))
    # Switched off, nothing but non-finite points goes.
    off = GeometryConfig(voxel_size_m=0.0, outlier_neighbors=0)
    xyz_nan = np.concatenate([xyz, [[np.nan, 0.0, 0.0]]])
    kept_xyz, kept_train = clean_points(xyz_nan, np.r_[train, 9].astype(np.uint8), off)
    assert len(kept_xyz) == len(xyz)
    np.testing.assert_array_equal(kept_train, train)


def test_same_input_gives_the_same_output():
    rng = np.random.default_rng(5)
    ground = ground_cloud(lambda x, y: GROUND_Z + 0.03 * x - 0.02 * y, noise=0.05, seed=3)
    clutter = rng.uniform([3.0, -15.0, -1.7], [40.0, 15.0, 0.5], (3000, 3))
    xyz = np.concatenate([ground, clutter])
    train = rng.integers(1, 20, len(xyz)).astype(np.uint8)
    a, b = run(xyz, train), run(xyz, train)
    np.testing.assert_array_equal(a.ground.planes, b.ground.planes)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.classes, b.classes)
    assert a.conflicts == b.conflicts
    # open3d's RANSAC runs in parallel: repeat, an order-dependent result shows up within a few.
    planes = {estimate_ground(xyz, DEFAULT_GRID, GeometryConfig(seed=7)).planes.tobytes()
              for _ in range(8)}
    assert len(planes) == 1


def test_config_is_validated():
    with pytest.raises(ValueError, match="obstacle_height_m"):
        GeometryConfig(obstacle_height_m=2.5, robot_height_m=2.0)
    with pytest.raises(ValueError, match="default_free_class"):
        GeometryConfig(default_free_class=CAR)


def test_pipeline_geometry_is_off_by_default_and_returns_conflicts():
    calib = kitti_calib()
    ground = ground_cloud(flat)
    patch = ((ground[:, 0] >= 15.0) & (ground[:, 0] < 17.0) & (ground[:, 1] >= -3.0)
             & (ground[:, 1] < -1.0))
    sem = SemanticPoints(ground.astype(np.float32), np.where(patch, CAR, ROAD).astype(np.uint8))
    size = (1242, 375)
    plain = points_to_bev_map(sem, calib, size)
    ref = scan_to_bev(sem.xyz, sem.train, calib, size)
    np.testing.assert_array_equal(plain.classes, ref.classes)
    np.testing.assert_array_equal(plain.mask, ref.mask)
    assert (plain.classes == CAR).sum() == 100

    out = points_to_bev_map_with_geometry(sem, calib, size, geometry=GeometryConfig())
    assert out.conflicts == {"obstacle_to_free": 100, "free_to_obstacle": 0,
                             "obstacle_to_unknown": 0}
    assert not (out.bev.classes == CAR).any()
    np.testing.assert_array_equal(out.bev.observed, plain.observed)
    np.testing.assert_array_equal(out.bev.mask, plain.mask)
    via_option = points_to_bev_map(sem, calib, size, geometry=GeometryConfig())
    np.testing.assert_array_equal(via_option.classes, out.bev.classes)

    # The stereo path's rule: the same cells stay unknown and join the inpainting mask.
    st = points_to_bev_map_with_geometry(sem, calib, size, geometry=STEREO_DEFAULT_GEOMETRY)
    assert st.conflicts == {"obstacle_to_free": 0, "free_to_obstacle": 0,
                            "obstacle_to_unknown": 100}
    bad = plain.classes == CAR
    assert (st.bev.classes[bad] == 0).all() and st.bev.mask[bad].all()
    np.testing.assert_array_equal(st.bev.classes[~bad], out.bev.classes[~bad])


def test_ground_only_obstacle_unknown_keeps_the_other_rule():
    # The mislabelled patch and the missed box of the test above, with the stereo rule: the
    # patch is left unknown, the box still becomes an obstacle (geometry never hides one).
    ground = ground_cloud(flat)
    patch = ((ground[:, 0] >= 15.0) & (ground[:, 0] < 17.0) & (ground[:, 1] >= -3.0)
             & (ground[:, 1] < -1.0))
    box = box_cloud(*BOX, GROUND_Z, GROUND_Z + 1.0)
    xyz = np.concatenate([ground, box])
    train = np.r_[np.where(patch, CAR, ROAD), np.full(len(box), ROAD)].astype(np.uint8)
    semantic = points_to_bev(xyz, train)
    res = apply_geometry(xyz, train, semantic, config=STEREO_DEFAULT_GEOMETRY)
    bad = semantic == CAR
    assert (res.classes[bad] == 0).all()
    assert res.conflicts.obstacle_to_unknown == 100 and res.conflicts.obstacle_to_free == 0
    missed = (semantic == ROAD) & (res.state == OBSTACLE)
    assert missed.sum() >= footprint(*BOX).sum()
    assert (res.classes[missed] == BUILDING).all()
    assert res.conflicts.total == 100 + int(missed.sum())
    with pytest.raises(ValueError, match="ground_only_obstacle"):
        GeometryConfig(ground_only_obstacle="obstacle")
