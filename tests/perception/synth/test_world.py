"""The procedural world: mesh builders, determinism, class mix, drives, truth BEV, ray casts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from perception.grid import DEFAULT_GRID
from perception.labels import CLASSES, raw_to_train
from perception.synth.mesh import (
    SemanticMesh,
    box,
    ellipsoid,
    extruded_polygon,
    flat_polygon,
    polygon_area,
    triangulate_polygon,
)
from perception.synth.world import PRESETS, SENSOR_HEIGHT_M, World

SIZE = 300.0


@pytest.fixture(scope="module")
def suburb() -> World:
    return World.generate("suburb", 7, size_m=SIZE)


@pytest.fixture(scope="module")
def downtown() -> World:
    return World.generate("downtown", 7, size_m=SIZE)


def _signed_volume(m: SemanticMesh) -> float:
    v = m.vertices.astype(np.float64)[m.triangles]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def _tri_area(m: SemanticMesh) -> np.ndarray:
    v = m.vertices.astype(np.float64)[m.triangles]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def _scene(m: SemanticMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(m.to_open3d_tensor())
    return scene


def _cast_down(scene, xy: np.ndarray, z0: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, z0, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    return ans["t_hit"].numpy(), ans["primitive_ids"].numpy()


# -- mesh builders -----------------------------------------------------------------------------


def test_box_is_closed_outward_and_has_its_volume() -> None:
    m = box((1.0, 2.0, 0.5), (4.0, 2.0, 1.0), 0.7, 10, instance=3, albedo=(0.2, 0.4, 0.6))
    assert m.n_triangles == 12
    assert _signed_volume(m) == pytest.approx(8.0, rel=1e-5)
    assert set(m.tri_class.tolist()) == {10} and set(m.tri_instance.tolist()) == {3}
    np.testing.assert_allclose(m.vertices[:, 2].min(), 0.0, atol=1e-6)


def test_triangulation_of_a_concave_polygon_covers_its_area() -> None:
    # An L shape (concave), given clockwise to check re-orientation.
    poly = np.array([[0, 0], [0, 4], [1, 4], [1, 1], [3, 1], [3, 0]], float)[::-1]
    tri = triangulate_polygon(poly)
    assert tri.shape == (4, 3)
    m = flat_polygon(poly, 0.0, 40)
    assert _tri_area(m).sum() == pytest.approx(abs(polygon_area(poly)))
    v = m.vertices[m.triangles]
    normal_z = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2]
    assert np.all(normal_z > 0)  # faces up


def test_flat_polygon_with_a_hole_leaves_the_hole_open() -> None:
    outer = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    hole = np.array([[3, 3], [7, 3], [7, 7], [3, 7]], float)
    m = flat_polygon(outer, 0.13, 48, holes=[hole])
    assert _tri_area(m).sum() == pytest.approx(100.0 - 16.0)
    t, _ = _cast_down(_scene(m), np.array([[5.0, 5.0], [1.0, 1.0]]))
    assert np.isinf(t[0]) and t[1] == pytest.approx(50.0 - 0.13, abs=1e-4)


def test_extrusion_and_ellipsoid_enclose_positive_volume() -> None:
    poly = np.array([[0, 0], [6, 0], [6, 2], [2, 2], [2, 5], [0, 5]], float)  # concave
    b = extruded_polygon(poly, 0.0, 3.0, 50)
    assert _signed_volume(b) == pytest.approx(abs(polygon_area(poly)) * 3.0, rel=1e-5)
    e = ellipsoid((0, 0, 5), (2.0, 1.5, 1.0), 70, segments=12, rings=8)
    vol = _signed_volume(e)
    assert 0.7 * (4 / 3) * np.pi * 3.0 < vol < (4 / 3) * np.pi * 3.0


def test_concat_rebases_indices_and_validates() -> None:
    a = box((0, 0, 0.5), (1, 1, 1), 0.0, 10)
    b = box((5, 0, 0.5), (1, 1, 1), 0.0, 50)
    m = SemanticMesh.concat([a, SemanticMesh.empty(), b])
    assert m.n_triangles == 24 and m.n_vertices == 16
    assert m.triangles[12:].min() == 8
    with pytest.raises(ValueError, match="triangle index"):
        SemanticMesh(a.vertices, a.triangles + 100, a.tri_class, a.tri_instance, a.tri_albedo)


# -- world generation --------------------------------------------------------------------------


def test_generation_is_deterministic_per_seed() -> None:
    one = World.generate("residential", 3, size_m=200.0)
    again = World.generate("residential", 3, size_m=200.0)
    for name in ("vertices", "triangles", "tri_class", "tri_instance", "tri_albedo"):
        np.testing.assert_array_equal(getattr(one.mesh, name), getattr(again.mesh, name))
    np.testing.assert_array_equal(one.truth, again.truth)
    other = World.generate("residential", 4, size_m=200.0)
    assert other.mesh.n_triangles != one.mesh.n_triangles or not np.array_equal(
        other.mesh.vertices, one.mesh.vertices
    )


def test_mesh_classes_are_valid_static_raw_ids(suburb: World, downtown: World) -> None:
    valid = {c.raw for c in CLASSES if c.train > 0 and not c.moving}
    for w in (suburb, downtown):
        used = set(np.unique(w.mesh.tri_class).tolist())
        assert used <= valid, used - valid
        assert {40, 48, 50, 70, 72, 10, 60} <= used
        assert np.all((w.mesh.tri_albedo >= 0) & (w.mesh.tri_albedo <= 1))
        lo, hi = w.mesh.bounds()
        assert lo[0] >= -5 and lo[1] >= -5 and hi[0] <= SIZE + 5 and hi[1] <= SIZE + 5  # crowns overhang


def test_unknown_preset_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown world preset 'mars'"):
        World.generate("mars", 0)


def _shares(w: World, n: int = 12) -> np.ndarray:
    poses = w.drive(600, 3)
    hist = np.zeros(20)
    for p in poses[:: len(poses) // n]:
        hist += np.bincount(w.truth_bev(p, DEFAULT_GRID).ravel(), minlength=20)
    return hist / hist[1:].sum()


def test_truth_bev_class_mix_suburb_is_green(suburb: World) -> None:
    s = _shares(suburb)
    road, sidewalk, building, vegetation, terrain = s[9], s[11], s[13], s[15], s[17]
    assert min(road, sidewalk, building, vegetation, terrain) > 0.01
    assert road + sidewalk + building + vegetation + terrain > 0.8
    assert vegetation + terrain > 0.4 and vegetation + terrain > 2 * building


def test_truth_bev_class_mix_downtown_is_built_up(downtown: World) -> None:
    s = _shares(downtown)
    road, sidewalk, building, vegetation, terrain = s[9], s[11], s[13], s[15], s[17]
    assert min(road, sidewalk, building, vegetation, terrain) > 0.005
    assert road + sidewalk + building + vegetation + terrain > 0.75
    assert building > 0.2 and building > vegetation + terrain and sidewalk > 0.08


# -- driving -----------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["suburb", "downtown"])
def test_drive_stays_on_the_road_and_moves_smoothly(preset: str, suburb: World,
                                                    downtown: World) -> None:  # fmt: skip
    w = suburb if preset == "suburb" else downtown
    speed, dt = 10.0, 0.1
    poses = w.drive(3000, 11, speed_mps=speed, dt=dt)
    assert poses.shape == (3000, 4, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[:, 2, 3], SENSOR_HEIGHT_M)
    np.testing.assert_allclose(np.linalg.det(poses[:, :3, :3]), 1.0, atol=1e-9)
    xy = poses[:, :2, 3]
    step = np.hypot(*np.diff(xy, axis=0).T)
    assert np.all(np.abs(step - speed * dt) < 0.05 * speed * dt)
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(yaw))))
    assert dyaw.max() < 0.3  # no jumps: at 1 m a frame, radius > ~3.5 m
    # The whole car (1.8 m wide, from 1 m behind to 2.6 m ahead of the lidar) stays on road.
    c, s = np.cos(yaw), np.sin(yaw)
    for dx in (-1.0, 2.6):
        for dy in (-0.9, 0.9):
            assert np.all(w.on_road(xy[:, 0] + c * dx - s * dy, xy[:, 1] + s * dx + c * dy))
    # It goes places: in 3 km every street of the (300 m) network is driven. A fixed count of
    # visited places depended on how many streets the seed's world happens to have (a world
    # of one loop visits few), so the check is relative to the network.
    pts, ids = w.network.centerline_points(2.0)
    nearest = np.argmin(((xy[::10, None, :] - pts[None]) ** 2).sum(-1), axis=1)
    streets = {i for i, e in enumerate(w.network.edges) if not e.stub}
    assert len(streets) >= 4 and streets <= set(ids[nearest].tolist())
    again = w.drive(3000, 11, speed_mps=speed, dt=dt)
    np.testing.assert_array_equal(poses, again)


def test_drive_keeps_right(suburb: World) -> None:
    poses = suburb.drive(400, 5)
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    xy = poses[:, :2, 3]
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    # Road extends further to the left of the car than to its right (lane on the right).
    def reach(sign: float) -> np.ndarray:
        out = np.zeros(len(xy))
        for d in np.arange(0.2, 12.0, 0.2):
            p = xy + sign * d * left
            on = suburb.on_road(p[:, 0], p[:, 1])
            out = np.where((out == 0) & ~on, d, out)
        return out

    assert np.median(reach(1.0) - reach(-1.0)) > 1.0


# -- truth BEV ---------------------------------------------------------------------------------


def test_truth_bev_orientation_left_is_up(suburb: World) -> None:
    pose = suburb.drive(5, 0)[2]
    truth = suburb.truth.copy()
    # Paint a 1 m car disc 10 m ahead and 8 m to the left of the sensor.
    p = pose @ np.array([10.0, 8.0, 0.0, 1.0])
    suburb.frame.fill_disc(truth, p[:2], 0.5, 1)
    w = replace(suburb, truth=truth)
    bev = w.truth_bev(pose, DEFAULT_GRID)
    rows, cols = np.nonzero((bev == 1) & (suburb.truth_bev(pose, DEFAULT_GRID) != 1))
    assert len(rows) > 0
    assert rows.mean() < DEFAULT_GRID.rows / 2
    r, c = DEFAULT_GRID.xy_to_cell(np.array(10.0), np.array(8.0))
    assert abs(rows.mean() - r - 0.5) < 1.5 and abs(cols.mean() - c - 0.5) < 1.5


def test_truth_bev_keeps_thin_diagonal_fences_connected(suburb: World) -> None:
    pose = np.eye(4)
    pose[:2, 3] = (100.0, 100.0)
    pose[:2, :2] = [[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]]
    truth = np.full_like(suburb.truth, 17)
    a, b = pose @ [5.0, -20.0, 0, 1], pose @ [45.0, 15.0, 0, 1]
    suburb.frame.draw_polyline(truth, np.array([a[:2], b[:2]]), 14, 0.2)
    bev = replace(suburb, truth=truth).truth_bev(pose, DEFAULT_GRID)
    from scipy import ndimage

    _, n = ndimage.label(bev == 14, structure=np.ones((3, 3)))
    assert n == 1 and (bev == 14).sum() > 150


def test_truth_bev_outside_the_world_is_unknown(suburb: World) -> None:
    pose = np.eye(4)
    pose[:2, 3] = (SIZE - 10.0, SIZE / 2)  # near the east edge, looking east
    bev = suburb.truth_bev(pose, DEFAULT_GRID)
    cols_out = int(10.0 / DEFAULT_GRID.resolution)
    assert np.all(bev[:, cols_out + 2 :] == 0) and np.all(bev[:, : cols_out - 2] > 0)


# -- ray casting -------------------------------------------------------------------------------


def test_downward_rays_see_the_ground_classes_and_heights(suburb: World) -> None:
    scene = _scene(suburb.mesh)
    pose = suburb.drive(3, 2)[0]
    t, pid = _cast_down(scene, pose[None, :2, 3])
    assert suburb.mesh.tri_class[pid[0]] in (40, 60) and 50.0 - t[0] == pytest.approx(0.0, abs=0.01)
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, SIZE, (20000, 2))
    t, pid = _cast_down(scene, xy)
    assert np.all(np.isfinite(t))  # no cracks
    hit = raw_to_train(suburb.mesh.tri_class[pid])
    truth = suburb.frame.lookup(suburb.truth, xy[:, 0], xy[:, 1])
    ground = raw_to_train(suburb.frame.lookup(suburb.ground, xy[:, 0], xy[:, 1]))
    z = 50.0 - t
    # Where the truth shows bare ground and the ray reaches the ground (not a crown above the
    # BEV ceiling, which the truth ignores by design), mesh and raster agree.
    bare = (truth == ground) & (z < 0.5)
    assert bare.mean() > 0.4
    assert np.mean(hit[bare] == ground[bare]) > 0.98
    raised = suburb.frame.lookup(suburb.raised, xy[:, 0], xy[:, 1])
    z_exp = np.where(raised, suburb.config.curb_height_m, 0.0)
    assert np.mean(np.abs(z - z_exp)[bare] < 0.03) > 0.98
    objects = truth != ground
    assert np.mean(hit[objects] == truth[objects]) > 0.85  # crowns are lumpy


def test_presets_cover_suburb_downtown_residential() -> None:
    assert {"suburb", "downtown", "residential"} <= set(PRESETS)
    assert PRESETS["downtown"].building_height_m[1] > PRESETS["suburb"].building_height_m[1]
