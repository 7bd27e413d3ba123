"""Hits on coplanar triangles that overlap or share edges do not depend on Embree's BVH: the
same mesh with its triangles in another order (another BVH, as another machine's builder or
ISA would give) casts the same labels and normals, and simulates the same scan byte for byte."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from perception.synth.coplanar import CoplanarTies
from perception.synth.lidar import LidarConfig, MeshScene, simulate_scan


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_instance: np.ndarray
    tri_albedo: np.ndarray


def _patches(n: int = 40) -> Mesh:
    """n x n unit squares of ground at z = 0 (terrain, 72) under an overlapping, coplanar
    other-ground patch (49) and a road strip (40) sharing edges with the terrain."""
    verts: list[list[float]] = []
    tris: list[list[int]] = []
    cls: list[int] = []

    def quad(x0: float, y0: float, x1: float, y1: float, c: int) -> None:
        k = len(verts)
        verts.extend([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
        tris.extend([[k, k + 1, k + 2], [k, k + 2, k + 3]])
        cls.extend([c, c])

    for i in range(n):
        for j in range(n):
            quad(i, j, i + 1, j + 1, 72)
    quad(2.5, 2.5, 8.5, 9.5, 49)  # overlaps the terrain
    quad(n, 0, n + 3, n, 40)  # shares the edge x = n
    t = len(tris)
    return Mesh(np.asarray(verts, np.float32), np.asarray(tris, np.int32),
                np.asarray(cls, np.uint16), np.zeros(t, np.uint16),
                np.full((t, 3), 0.5, np.float32))  # fmt: skip


def _permuted(m: Mesh, perm: np.ndarray) -> Mesh:
    return Mesh(m.vertices, m.triangles[perm], m.tri_class[perm], m.tri_instance[perm],
                m.tri_albedo[perm])  # fmt: skip


def _rays() -> tuple[np.ndarray, np.ndarray]:
    """A fan of rays from 1.7 m above the ground down onto it (many hits, regular angles)."""
    az, el = np.meshgrid(np.linspace(-np.pi, np.pi, 720, endpoint=False),
                         np.deg2rad(np.linspace(-8.0, -40.0, 64)))  # fmt: skip
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return np.array([7.0, 6.0, 1.7], np.float32), d.reshape(-1, 3).astype(np.float32)


def test_ties_are_found() -> None:
    m = _patches()
    attr = np.unique(m.tri_class, return_inverse=True)[1]
    ties = CoplanarTies.of(m.vertices, m.triangles, attr)
    assert (ties.axis == 2).all()  # every triangle lies in z = 0
    # flagged: the other-ground patch, the terrain under and around it, the road and the
    # terrain column beside it; not the terrain far from both
    assert ties.flagged[-4:].all()
    assert not ties.flagged[0]
    neighbours = ties.neighbours[ties.indptr[-4] : ties.indptr[-3]]
    assert len(neighbours) and (m.tri_class[neighbours] == 72).all()


def test_labels_do_not_depend_on_the_triangle_order() -> None:
    m = _patches()
    perm = np.arange(len(m.triangles))[::-1].copy()  # reversed: another BVH
    a, b = MeshScene(m), MeshScene(_permuted(m, perm))
    o, d = _rays()
    raw_a = a.scene.cast_rays(_o3d_rays(o, d))["primitive_ids"].numpy().astype(np.int64)
    raw_b = b.scene.cast_rays(_o3d_rays(o, d))["primitive_ids"].numpy().astype(np.int64)
    hit = raw_a < len(perm)
    # Embree alone: the two BVHs pick different triangles (and labels) where patches overlap
    assert (m.tri_class[raw_a[hit]] != m.tri_class[perm[raw_b[hit]]]).any()
    ta, pa, na = a.cast(o, d)
    tb, pb, nb = b.cast(o, d)
    assert (pa >= 0).sum() > 40000
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(na, nb)
    # the same labels (the triangle itself may be another one with the same attributes)
    np.testing.assert_array_equal(pa >= 0, pb >= 0)
    np.testing.assert_array_equal(a.tri_class[pa[pa >= 0]], b.tri_class[pb[pb >= 0]])
    # the overlap is settled to the smallest attribute: other-ground (49) under terrain (72)
    p = o + ta[:, None] * d
    over = (pa >= 0) & (p[:, 0] > 2.6) & (p[:, 0] < 8.4) & (p[:, 1] > 2.6) & (p[:, 1] < 9.4)
    assert over.sum() > 1000 and (m.tri_class[pa[over]] == 49).all()
    np.testing.assert_array_equal(na[pa >= 0], np.tile([0.0, 0.0, 1.0], ((pa >= 0).sum(), 1)))


def _o3d_rays(o: np.ndarray, d: np.ndarray):  # noqa: ANN202 - an open3d tensor
    import open3d as o3d

    rays = np.concatenate([np.broadcast_to(o, d.shape), d], axis=1)
    return o3d.core.Tensor(np.ascontiguousarray(rays, np.float32))


def test_scans_hash_the_same_for_two_bvhs() -> None:
    """simulate_scan over the patches and over them in reverse order: the same bytes."""
    m = _patches()
    cfg = LidarConfig(azimuth_steps=512)
    pose = np.eye(4)
    pose[:3, 3] = [20.0, 20.0, cfg.mount_height_m]

    def digest(mesh: Mesh) -> str:
        scan = simulate_scan(MeshScene(mesh), pose, cfg, np.random.default_rng(7))
        assert len(scan.points) > 10000
        return hashlib.sha256(scan.points.tobytes() + scan.labels.tobytes()).hexdigest()

    assert digest(m) == digest(_permuted(m, np.arange(len(m.triangles))[::-1].copy()))


def test_a_hit_on_a_shared_edge_settles_to_one_triangle() -> None:
    """A tilted quad split along its diagonal into two triangles of other albedos: a hit on the
    diagonal gets the same triangle and normal whichever of the two Embree reported; a hit
    inside one of them keeps it."""
    v = np.array([[0, 0, 0], [4, 0, 1], [4, 4, 3], [0, 4, 2]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    ties = CoplanarTies.of(v, tris, np.array([1, 0]))
    assert not ties.flagged.any()  # not an axis-aligned plane: only the edge rule applies
    origin = np.array([[2.0, 2.0, 10.0]], np.float32)
    on_edge = np.array([2.0, 2.0, 1.5])  # the diagonal's midpoint
    inside = np.array([3.0, 1.0, 1.25])  # in triangle 0 only
    outcomes = []
    for target, tri in ((on_edge, 0), (on_edge, 1), (inside, 0)):
        d = (target - origin[0]).astype(np.float32)[None]
        t = np.array([1.0], np.float32)
        prim = np.array([tri])
        normals = np.zeros((1, 3), np.float32)
        ties.resolve(origin, d, t, prim, normals)
        outcomes.append((int(prim[0]), normals[0].tolist()))
    assert outcomes[0] == outcomes[1]
    assert outcomes[0][0] == 1  # the lower attribute id
    assert outcomes[2][0] == 0
