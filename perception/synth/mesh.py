"""Triangle meshes with a SemanticKITTI class, an instance id and a colour per triangle.

World frame: metres, x east, y north, z up, the road surface at z = 0. Every builder returns a
``SemanticMesh`` whose triangles wind counter-clockwise seen from outside (normals point out),
so a ray caster can tell front from back faces if it wants to.

``tri_class`` holds RAW SemanticKITTI ids (40 road, 50 building, 70 vegetation, ...); convert
with ``perception.labels.raw_to_train`` where train ids are needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

__all__ = [
    "SemanticMesh",
    "box",
    "extruded_polygon",
    "flat_polygon",
    "cylinder",
    "ellipsoid",
    "quad",
    "triangulate_polygon",
    "bridge_holes",
    "polygon_area",
]

Rgb = Sequence[float] | np.ndarray


@dataclass(frozen=True)
class SemanticMesh:
    """A triangle soup with per-triangle semantics.

    vertices (V, 3) float32 metres; triangles (T, 3) int32 vertex indices; tri_class (T,)
    uint16 raw SemanticKITTI ids; tri_instance (T,) uint16 (0 = no instance); tri_albedo
    (T, 3) float32 RGB in [0, 1].
    """

    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_instance: np.ndarray
    tri_albedo: np.ndarray

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        t = np.ascontiguousarray(self.triangles, dtype=np.int32).reshape(-1, 3)
        n = len(t)
        c = np.ascontiguousarray(self.tri_class, dtype=np.uint16).reshape(-1)
        i = np.ascontiguousarray(self.tri_instance, dtype=np.uint16).reshape(-1)
        a = np.ascontiguousarray(self.tri_albedo, dtype=np.float32).reshape(-1, 3)
        if len(c) != n or len(i) != n or len(a) != n:
            raise ValueError(
                f"SemanticMesh: {n} triangles but {len(c)} classes, {len(i)} instances, "
                f"{len(a)} albedos"
            )
        if n and (t.min() < 0 or t.max() >= len(v)):
            raise ValueError(f"SemanticMesh: triangle index outside 0..{len(v) - 1}")
        for name, arr in (("vertices", v), ("triangles", t), ("tri_class", c),
                          ("tri_instance", i), ("tri_albedo", a)):  # fmt: skip
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @staticmethod
    def empty() -> SemanticMesh:
        return SemanticMesh(
            np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.uint16),
            np.zeros(0, np.uint16), np.zeros((0, 3), np.float32),
        )  # fmt: skip

    @staticmethod
    def concat(meshes: Sequence[SemanticMesh]) -> SemanticMesh:
        """One mesh holding all triangles of ``meshes`` (in order; indices re-based)."""
        meshes = [m for m in meshes if m.n_triangles]
        if not meshes:
            return SemanticMesh.empty()
        offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
        return SemanticMesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
            np.concatenate([m.tri_class for m in meshes]),
            np.concatenate([m.tri_instance for m in meshes]),
            np.concatenate([m.tri_albedo for m in meshes]),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min xyz, max xyz) of the vertices, metres."""
        return self.vertices.min(0), self.vertices.max(0)

    def to_open3d_tensor(self):  # -> open3d.t.geometry.TriangleMesh
        """An ``open3d.t.geometry.TriangleMesh`` (positions float32, indices int32).

        Triangle order is kept, so a ``RaycastingScene`` hit's ``primitive_ids`` index
        ``tri_class`` / ``tri_instance`` / ``tri_albedo`` directly (one mesh per scene).
        """
        import open3d as o3d

        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.array(self.vertices, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.array(self.triangles, np.int32))
        return mesh


def _mesh(v: np.ndarray, t: np.ndarray, cls: int, instance: int, albedo: Rgb,
          jitter: float = 0.0, rng: np.random.Generator | None = None) -> SemanticMesh:  # fmt: skip
    n = len(t)
    a = np.broadcast_to(np.asarray(albedo, np.float32).reshape(-1, 3), (n, 3)).copy()
    if jitter > 0 and n:
        gen = rng if rng is not None else np.random.default_rng(0)
        a *= 1.0 + jitter * gen.standard_normal((n, 1)).astype(np.float32)
    np.clip(a, 0.0, 1.0, out=a)
    return SemanticMesh(
        v, t, np.full(n, cls, np.uint16), np.full(n, instance, np.uint16), a
    )


# ---------------------------------------------------------------------------------------------
# Polygon triangulation (ear clipping; handles concave simple polygons)


def polygon_area(xy: np.ndarray) -> float:
    """Signed area (m^2) of a closed polygon (N, 2); > 0 counter-clockwise."""
    xy = np.asarray(xy, np.float64)
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@numba.njit(cache=True)
def _earclip(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    n = x.shape[0]
    out = np.empty((max(n - 2, 0), 3), np.int32)
    if n < 3:
        return out[:0]
    prv = np.empty(n, np.int64)
    nxt = np.empty(n, np.int64)
    for k in range(n):
        prv[k] = (k - 1) % n
        nxt[k] = (k + 1) % n
    alive = np.ones(n, np.bool_)
    count = 0
    remaining = n
    i = 0
    stall = 0
    eps = 1e-12
    while remaining > 3:
        p = prv[i]
        q = nxt[i]
        cross = (x[i] - x[p]) * (y[q] - y[p]) - (y[i] - y[p]) * (x[q] - x[p])
        ear = False
        if cross <= eps:
            # Reflex or collinear: collinear vertices are dropped without a triangle.
            if abs(cross) <= eps and stall > 0:
                alive[i] = False
                nxt[p] = q
                prv[q] = p
                remaining -= 1
                i = q
                stall = 0
                continue
        else:
            ear = True
            k = nxt[q]
            while k != p:
                # Only vertices not shared with the candidate can block it.
                if not ((x[k] == x[p] and y[k] == y[p]) or (x[k] == x[i] and y[k] == y[i])
                        or (x[k] == x[q] and y[k] == y[q])):  # fmt: skip
                    d1 = (x[i] - x[p]) * (y[k] - y[p]) - (y[i] - y[p]) * (x[k] - x[p])
                    d2 = (x[q] - x[i]) * (y[k] - y[i]) - (y[q] - y[i]) * (x[k] - x[i])
                    d3 = (x[p] - x[q]) * (y[k] - y[q]) - (y[p] - y[q]) * (x[k] - x[q])
                    if d1 >= 0 and d2 >= 0 and d3 >= 0:
                        ear = False
                        break
                k = nxt[k]
        if ear or stall > 2 * remaining:
            # A stalled loop means a self-touching input: clip anyway so we always finish.
            out[count, 0] = p
            out[count, 1] = i
            out[count, 2] = q
            count += 1
            alive[i] = False
            nxt[p] = q
            prv[q] = p
            remaining -= 1
            i = p
            stall = 0
        else:
            i = q
            stall += 1
    # Last triangle.
    first = -1
    for k in range(n):
        if alive[k]:
            first = k
            break
    a = first
    b = nxt[a]
    c = nxt[b]
    cross = (x[b] - x[a]) * (y[c] - y[a]) - (y[b] - y[a]) * (x[c] - x[a])
    if abs(cross) > eps:
        out[count, 0] = a
        out[count, 1] = b
        out[count, 2] = c
        count += 1
    return out[:count]


def _crosses(m: np.ndarray, v: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Does segment m-v properly cross any segment a[i]-b[i]? (Shared end points don't count.)"""
    if not len(a):
        return False
    share = (np.all(a == m, 1) | np.all(a == v, 1) | np.all(b == m, 1) | np.all(b == v, 1))

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    o1 = orient(m, v, a)
    o2 = orient(m, v, b)
    o3 = orient(a, b, m)
    o4 = orient(a, b, v)
    hit = (o1 * o2 < 0) & (o3 * o4 < 0) & ~share
    return bool(hit.any())


def bridge_holes(outer: np.ndarray, holes: Sequence[np.ndarray]) -> np.ndarray:
    """One weakly simple outline (N, 2) from a counter-clockwise outer ring and clockwise (or
    any-winding: they are reoriented) holes, each joined to the outline by a two-way cut to its
    nearest visible vertex. Feed the result to ``triangulate_polygon``."""
    poly = np.asarray(outer, np.float64)
    if polygon_area(poly) < 0:
        poly = poly[::-1]
    hs = []
    for h in holes:
        h = np.asarray(h, np.float64)
        if len(h) < 3:
            continue
        hs.append(h[::-1] if polygon_area(h) > 0 else h)
    hs.sort(key=lambda h: -float(h[:, 0].max()))
    for k, h in enumerate(hs):
        m_i = int(np.argmax(h[:, 0]))
        m = h[m_i]
        others = [x for j, x in enumerate(hs) if j > k]
        ea = np.concatenate([poly] + [h] + others)
        eb = np.concatenate([np.roll(poly, -1, 0), np.roll(h, -1, 0)] + [np.roll(x, -1, 0) for x in others])
        order = np.argsort(np.hypot(*(poly - m).T))
        vi = int(order[0])
        for cand in order[:200]:
            if not _crosses(m, poly[cand], ea, eb):
                vi = int(cand)
                break
        ring = np.concatenate([h[m_i:], h[: m_i + 1]])
        poly = np.concatenate([poly[: vi + 1], ring, poly[vi:]])
    return poly


def triangulate_polygon(xy: np.ndarray) -> np.ndarray:
    """Ear-clip a simple polygon (N, 2) (either winding, concave allowed, not closed by a
    repeated first point) -> (T, 3) int32 indices into ``xy``, counter-clockwise.

    Consecutive duplicate points are tolerated; a self-touching outline still gives triangles
    (some may overlap) rather than failing.
    """
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"polygon must be (N, 2), got {xy.shape}")
    if len(xy) > 1 and np.all(xy[0] == xy[-1]):
        xy = xy[:-1]
    if len(xy) < 3:
        return np.zeros((0, 3), np.int32)
    idx = np.arange(len(xy))
    if polygon_area(xy) < 0:
        idx = idx[::-1]
    tri = _earclip(np.ascontiguousarray(xy[idx, 0]), np.ascontiguousarray(xy[idx, 1]))
    return idx[tri].astype(np.int32)


# ---------------------------------------------------------------------------------------------
# Builders


def quad(corners_xyz: np.ndarray, cls: int, instance: int = 0, albedo: Rgb = (0.5, 0.5, 0.5)
         ) -> SemanticMesh:  # fmt: skip
    """One planar quad (4, 3) given counter-clockwise as seen from its front side."""
    v = np.asarray(corners_xyz, np.float32).reshape(4, 3)
    return _mesh(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), cls, instance, albedo)


_BOX_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2],  # bottom (z-)
        [4, 5, 6], [4, 6, 7],  # top (z+)
        [0, 1, 5], [0, 5, 4],  # y- side
        [1, 2, 6], [1, 6, 5],  # x+ side
        [2, 3, 7], [2, 7, 6],  # y+ side
        [3, 0, 4], [3, 4, 7],  # x- side
    ],
    np.int32,
)  # fmt: skip


def box(center: Sequence[float], size: Sequence[float], yaw: float, cls: int, instance: int = 0,
        albedo: Rgb = (0.5, 0.5, 0.5), jitter: float = 0.0,
        rng: np.random.Generator | None = None, bottom: bool = True) -> SemanticMesh:  # fmt: skip
    """Box centred at ``center`` (x, y, z, metres) with ``size`` (length along the yaw
    direction, width, height) rotated by ``yaw`` (radians, about z). 12 triangles (10 without
    the bottom face)."""
    cx, cy, cz = (float(c) for c in center)
    lx, ly, lz = (0.5 * float(s) for s in size)
    local = np.array(
        [[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]], np.float64
    )
    c, s = np.cos(yaw), np.sin(yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + (cx, cy)
    v = np.zeros((8, 3), np.float64)
    v[:4, :2] = xy
    v[4:, :2] = xy
    v[:4, 2] = cz - lz
    v[4:, 2] = cz + lz
    faces = _BOX_FACES if bottom else _BOX_FACES[2:]
    return _mesh(v, faces, cls, instance, albedo, jitter, rng)


def flat_polygon(polygon_xy: np.ndarray, z: float, cls: int, instance: int = 0,
                 albedo: Rgb = (0.5, 0.5, 0.5), jitter: float = 0.0,
                 rng: np.random.Generator | None = None,
                 holes: Sequence[np.ndarray] = ()) -> SemanticMesh:  # fmt: skip
    """A horizontal polygon (N, 2) at height ``z``, facing up; concave outlines and holes
    (list of (M, 2) rings) allowed."""
    xy = np.asarray(polygon_xy, np.float64)
    if len(holes):
        xy = bridge_holes(xy, holes)
    tri = triangulate_polygon(xy)
    v = np.column_stack([xy, np.full(len(xy), z)])
    return _mesh(v, tri, cls, instance, albedo, jitter, rng)


def extruded_polygon(polygon_xy: np.ndarray, z0: float, z1: float, cls: int, instance: int = 0,
                     albedo: Rgb = (0.5, 0.5, 0.5), roof_albedo: Rgb | None = None,
                     jitter: float = 0.0, rng: np.random.Generator | None = None,
                     roof_cls: int | None = None) -> SemanticMesh:  # fmt: skip
    """A prism over a simple polygon (N, 2): outward walls from ``z0`` to ``z1`` plus a flat
    roof at ``z1`` (no floor: it stands on the ground)."""
    xy = np.asarray(polygon_xy, np.float64)
    if len(xy) > 1 and np.all(xy[0] == xy[-1]):
        xy = xy[:-1]
    if polygon_area(xy) < 0:
        xy = xy[::-1]
    n = len(xy)
    bottom = np.column_stack([xy, np.full(n, z0)])
    top = np.column_stack([xy, np.full(n, z1)])
    v = np.concatenate([bottom, top])
    k = np.arange(n)
    k1 = (k + 1) % n
    walls = np.concatenate(
        [np.column_stack([k, k1, k1 + n]), np.column_stack([k, k1 + n, k + n])]
    )
    walls_mesh = _mesh(v, walls, cls, instance, albedo, jitter, rng)
    roof = flat_polygon(
        xy, z1, cls if roof_cls is None else roof_cls, instance,
        albedo if roof_albedo is None else roof_albedo, jitter, rng,
    )  # fmt: skip
    return SemanticMesh.concat([walls_mesh, roof])


def cylinder(center_xy: Sequence[float], z0: float, z1: float, radius: float, cls: int,
             instance: int = 0, albedo: Rgb = (0.5, 0.5, 0.5), segments: int = 8,
             top: bool = True) -> SemanticMesh:  # fmt: skip
    """Vertical cylinder (prism with ``segments`` sides) from ``z0`` to ``z1``, with a top cap."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    xy = np.column_stack([np.cos(a), np.sin(a)]) * radius + np.asarray(center_xy, np.float64)
    if top:
        return extruded_polygon(xy, z0, z1, cls, instance, albedo)
    n = segments
    v = np.concatenate(
        [np.column_stack([xy, np.full(n, z0)]), np.column_stack([xy, np.full(n, z1)])]
    )
    k = np.arange(n)
    k1 = (k + 1) % n
    t = np.concatenate([np.column_stack([k, k1, k1 + n]), np.column_stack([k, k1 + n, k + n])])
    return _mesh(v, t, cls, instance, albedo)


def ellipsoid(center: Sequence[float], radii: Sequence[float], cls: int, instance: int = 0,
              albedo: Rgb = (0.5, 0.5, 0.5), segments: int = 8, rings: int = 5,
              roughness: float = 0.0, rng: np.random.Generator | None = None,
              jitter: float = 0.0) -> SemanticMesh:  # fmt: skip
    """Closed UV ellipsoid (tree crowns, bushes): ``segments`` around, ``rings`` bands from pole
    to pole; ``roughness`` scales each vertex's radius by 1 + roughness * N(0, 1) (clipped)
    for a lumpy crown. Triangles: 2 * segments * (rings - 1)."""
    if rings < 2 or segments < 3:
        raise ValueError("ellipsoid needs rings >= 2 and segments >= 3")
    gen = rng if rng is not None else np.random.default_rng(0)
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]  # ring polar angles (no poles)
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack(
        [st * np.cos(phi)[None], st * np.sin(phi)[None], np.broadcast_to(ct, (rings - 1, segments))],
        axis=-1,
    ).reshape(-1, 3)
    unit = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    if roughness > 0:
        unit *= np.clip(1.0 + roughness * gen.standard_normal((len(unit), 1)), 0.6, 1.4)
    v = unit * np.asarray(radii, np.float64) + np.asarray(center, np.float64)
    tris = []
    m = segments
    top_i, bot_i = 0, len(unit) - 1
    for j in range(m):
        tris.append((top_i, 1 + j, 1 + (j + 1) % m))
    for r in range(rings - 2):
        a0, b0 = 1 + r * m, 1 + (r + 1) * m
        for j in range(m):
            j1 = (j + 1) % m
            tris.append((a0 + j, b0 + j, b0 + j1))
            tris.append((a0 + j, b0 + j1, a0 + j1))
    last = 1 + (rings - 2) * m
    for j in range(m):
        tris.append((bot_i, last + (j + 1) % m, last + j))
    return _mesh(v, np.array(tris, np.int32), cls, instance, albedo, jitter, gen)
