"""Deterministic hits where a world mesh has coplanar triangles that touch or overlap.

Two triangles in the same plane that overlap (a terrain patch over an other-ground patch) or
share an edge give a ray that meets them there the *same* hit distance. Embree reports the
first of them its traversal finds, and that depends on the BVH: on the order of the
triangles, on the builder, the ISA and the thread count of the machine. The label (class,
instance, albedo) of such a ray, about 1 in 10,000 lidar rays of a world-v2 scene, was then
not a function of the scene alone (a regenerated sequence differed by a mask cell).

``CoplanarTies`` finds, once per mesh, the triangles lying in an axis-aligned plane (all three
vertices share one coordinate exactly: ground at z = c, walls at x = c or y = c, the only
planes where distinct triangles give bit-equal hit distances) and, for each, its coplanar
neighbours with other attributes that it touches within ``eps`` (both grown by ``eps`` along
their edge normals). For a ray whose hit lies on a triangle with such neighbours,
``resolve`` takes the smallest attribute id among that triangle and the neighbours whose grown
triangle holds the hit point (a triangle with it: the hit one if it has it, else the lowest
such id). Every triangle that holds the hit point touches the hit one, so that is the smallest
attribute of all triangles there: the same answer whichever of them Embree returned. Rays on
axis-aligned triangles get the plane's exact unit normal (Embree's is 1 or 1 - 2^-24 by
triangle). Attribute ids must not depend on the order of the triangles (e.g. the rank of a
triangle's (class, instance, albedo) among the distinct ones).

Edges are the other place where two triangles give one hit distance, in any plane: a ray
through the edge two triangles share (or the vertex several share) meets all of them there.
A hit within ``eps`` of an edge of its triangle takes, among the triangles sharing a vertex
with it (by coordinates) whose grown triangle holds the hit point, the one first in an order
that does not depend on the triangle order (attributes, then geometry), with its own unit
normal. Ties inside a triangle where a non-axis-aligned coplanar or crossing triangle meets
it are not settled (not seen in the worlds: 0 of 2.6 M lidar rays, 1 in 1.9 M camera rays
before the edges were).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CoplanarTies", "EPS_M"]

EPS_M = 1e-4  # metres: hit points this close to a triangle count as on it


def _grown_edges(p: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3, 2) 2-D triangles -> (unit outward edge normals (N, 3, 2), offsets (N, 3)) of the
    triangles grown by ``eps``: a point x is inside when ``n_k . x <= c_k`` for k = 0..2."""
    e = np.roll(p, -1, axis=1) - p  # edge k from vertex k to k + 1
    area2 = e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]
    sign = np.where(area2 > 0, 1.0, -1.0)[:, None]  # outward for either winding
    n = np.stack([e[..., 1], -e[..., 0]], axis=-1) * sign[..., None]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    c = np.einsum("nkj,nkj->nk", n, p) + eps
    return n, c


def _grown_vertices(n: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The vertices (N, 3, 2) of grown triangles: vertex k where edge lines k - 1 and k meet."""
    n0, c0 = np.roll(n, 1, axis=1), np.roll(c, 1, axis=1)
    det = n0[..., 0] * n[..., 1] - n0[..., 1] * n[..., 0]
    x = (c0 * n[..., 1] - c * n0[..., 1]) / det
    y = (n0[..., 0] * c - n[..., 0] * c0) / det
    return np.stack([x, y], axis=-1)


def _touching(va: np.ndarray, vb: np.ndarray, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Bool (P,): do the convex triangles va, vb (P, 3, 2) intersect (closed)? Separating axes:
    their edge normals na, nb (P, 3, 2)."""
    axes = np.concatenate([na, nb], axis=1)  # (P, 6, 2)
    pa = np.einsum("pkj,pvj->pkv", axes, va)
    pb = np.einsum("pkj,pvj->pkv", axes, vb)
    apart = (pa.max(axis=2) < pb.min(axis=2)) | (pb.max(axis=2) < pa.min(axis=2))
    return ~apart.any(axis=1)


def _candidate_pairs(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of boxes lo/hi (N, 2) that overlap: sweep along x, then check y."""
    order = np.argsort(lo[:, 0], kind="stable")
    lo_s, hi_s = lo[order], hi[order]
    end = np.searchsorted(lo_s[:, 0], hi_s[:, 0], side="right")
    start = np.arange(len(order)) + 1
    counts = np.maximum(end - start, 0)
    a = np.repeat(np.arange(len(order)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    b = np.repeat(start, counts) + offsets
    keep = (lo_s[a, 1] <= hi_s[b, 1]) & (lo_s[b, 1] <= hi_s[a, 1])
    i, j = order[a[keep]], order[b[keep]]
    return np.minimum(i, j), np.maximum(i, j)


def _vertex_neighbours(v: np.ndarray, n_tri: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr (T + 1,), neighbours) of the triangles sharing a vertex position with each
    triangle (``v`` (T, 3, 3) corners; positions compared exactly)."""
    bits = np.ascontiguousarray(v.reshape(-1, 3), dtype=np.float32).view(np.uint32)
    bits = bits.astype(np.int64)
    bits[(bits & 0x7FFFFFFF) == 0] = 0  # -0.0 is 0.0
    order = np.lexsort((bits[:, 2], bits[:, 1], bits[:, 0]))
    b_s = bits[order]
    new = np.ones(len(order), dtype=bool)
    new[1:] = (b_s[1:] != b_s[:-1]).any(axis=1)
    vid_s = np.cumsum(new) - 1
    tri_s = order // 3
    end = np.searchsorted(vid_s, vid_s, side="right")
    start = np.arange(len(vid_s)) + 1
    counts = np.maximum(end - start, 0)
    a = np.repeat(np.arange(len(vid_s)), counts)
    b = np.repeat(start, counts) + np.arange(counts.sum()) - np.repeat(
        np.cumsum(counts) - counts, counts)  # fmt: skip
    i, j = tri_s[a], tri_s[b]
    keep = i != j
    src = np.concatenate([i[keep], j[keep]])
    dst = np.concatenate([j[keep], i[keep]])
    code = np.sort(src * n_tri + dst)  # by triangle, then neighbour
    code = code[np.r_[True, code[1:] != code[:-1]]]
    indptr = np.zeros(n_tri + 1, dtype=np.int64)
    np.add.at(indptr, code // n_tri + 1, 1)
    return np.cumsum(indptr), code % n_tri


@dataclass(frozen=True)
class CoplanarTies:
    """The coplanar neighbours of the triangles where Embree's hit can depend on its BVH.

    flagged: (T,) bool, has neighbours; attr: (T,) int64 attribute id (winding included);
    axis: (T,) int8 plane axis (-1: not in an axis-aligned plane); normal_sign: (T,) float32,
    the sign of the triangle's normal along it; indptr / neighbours: CSR lists of each
    triangle's touching coplanar triangles with other attributes; edge_n (T, 3, 2) / edge_c
    (T, 3): the grown 2-D triangles (filled where needed)."""

    flagged: np.ndarray
    attr: np.ndarray
    axis: np.ndarray
    normal_sign: np.ndarray
    indptr: np.ndarray
    neighbours: np.ndarray
    edge_n: np.ndarray
    edge_c: np.ndarray
    corners: np.ndarray  # (T, 3, 3) float64 vertices
    unit_normal: np.ndarray  # (T, 3) float32
    rank: np.ndarray  # (T,) int64: an order of the triangles that ignores their ids
    by_rank: np.ndarray  # (T,) the triangle of each rank
    vn_indptr: np.ndarray  # CSR: the triangles sharing a vertex with each triangle
    vn: np.ndarray
    eps: float = EPS_M

    @classmethod
    def of(
        cls, vertices: np.ndarray, triangles: np.ndarray, attributes: np.ndarray,
        eps: float = EPS_M,
    ) -> CoplanarTies:  # fmt: skip
        """``vertices`` (V, 3), ``triangles`` (T, 3), ``attributes`` (T,) int: an id per
        distinct (class, instance, albedo, ...) of a triangle."""
        v = np.asarray(vertices, dtype=np.float32)[np.asarray(triangles, dtype=np.int64)]
        n_tri = len(v)
        v64 = v.astype(np.float64)
        normal = np.cross(v64[:, 1] - v64[:, 0], v64[:, 2] - v64[:, 0])
        axis = np.full(n_tri, -1, dtype=np.int8)
        for a in range(3):
            flat = (v[:, 0, a] == v[:, 1, a]) & (v[:, 1, a] == v[:, 2, a])
            axis[flat & (axis < 0) & (normal[:, a] != 0)] = a
        sign = np.zeros(n_tri, dtype=np.float32)
        on = axis >= 0
        sign[on] = np.sign(normal[on, axis[on]])
        attr = np.asarray(attributes, dtype=np.int64) * 2 + (sign > 0)  # winding too
        edge_n = np.zeros((n_tri, 3, 2))
        edge_c = np.zeros((n_tri, 3))
        pairs_i: list[np.ndarray] = []
        pairs_j: list[np.ndarray] = []
        idx = np.flatnonzero(on)
        keys = np.stack([axis[idx].astype(np.float64), v64[idx, 0, :][np.arange(len(idx)),
                                                                      axis[idx]]], axis=1)  # fmt: skip
        uniq, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.reshape(-1)
        order = np.argsort(group, kind="stable")
        bounds = np.searchsorted(group[order], np.arange(len(uniq) + 1))
        for g in range(len(uniq)):
            members = idx[order[bounds[g] : bounds[g + 1]]]
            if len(members) < 2 or len(np.unique(attr[members])) < 2:
                continue
            a = int(uniq[g, 0])
            p2 = v64[members][:, :, [k for k in range(3) if k != a]]
            n2, c2 = _grown_edges(p2, eps)
            grown = _grown_vertices(n2, c2)
            edge_n[members], edge_c[members] = n2, c2
            i, j = _candidate_pairs(grown.min(axis=1), grown.max(axis=1))
            touch = _touching(grown[i], grown[j], n2[i], n2[j])
            pairs_i.append(members[i[touch]])
            pairs_j.append(members[j[touch]])
        i = np.concatenate(pairs_i) if pairs_i else np.zeros(0, np.int64)
        j = np.concatenate(pairs_j) if pairs_j else np.zeros(0, np.int64)
        differ = attr[i] != attr[j]
        src = np.concatenate([i[differ], j[differ]])
        dst = np.concatenate([j[differ], i[differ]])
        order = np.lexsort((dst, src))
        src, dst = src[order], dst[order]
        indptr = np.zeros(n_tri + 1, dtype=np.int64)
        np.add.at(indptr, src + 1, 1)
        flagged = np.zeros(n_tri, dtype=bool)
        flagged[src] = True
        unit = (normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300))
        rows = np.column_stack([attr, np.sort(v64.reshape(n_tri, 3, 3), axis=1).reshape(n_tri, 9),
                                unit])  # fmt: skip
        by_rank = np.lexsort(rows.T[::-1])
        rank = np.empty(n_tri, dtype=np.int64)
        rank[by_rank] = np.arange(n_tri)
        vn_indptr, vn = _vertex_neighbours(v, n_tri)
        return cls(flagged, attr, axis, sign, np.cumsum(indptr), dst, edge_n, edge_c, v64,
                   unit.astype(np.float32), rank, by_rank, vn_indptr, vn, eps)  # fmt: skip

    @property
    def any(self) -> bool:
        return bool(self.flagged.any())

    def resolve(
        self, origins: np.ndarray, dirs: np.ndarray, t_hit: np.ndarray, prim: np.ndarray,
        normals: np.ndarray,
    ) -> None:  # fmt: skip
        """Settle, in place, the rays (N,) on axis-aligned triangles: ``normals`` (N, 3) the
        plane's unit normal, and where the hit triangle has neighbours, ``prim`` the triangle
        of the smallest attribute there (see the module docstring). ``origins`` / ``dirs``
        (N, 3), ``t_hit`` (N,) as cast."""
        hit = np.flatnonzero(prim >= 0)
        if len(hit):
            self._settle_edges(origins, dirs, t_hit, hit, prim, normals)
        rays = hit[self.flagged[prim[hit]]]
        if len(rays):
            prim[rays] = self._settle(origins, dirs, t_hit, rays, prim[rays])
        planar = hit[self.axis[prim[hit]] >= 0]
        if len(planar):
            tri = prim[planar]
            n = np.zeros((len(planar), 3), dtype=normals.dtype)
            n[np.arange(len(planar)), self.axis[tri]] = self.normal_sign[tri]
            normals[planar] = n

    def _settle_edges(
        self, origins: np.ndarray, dirs: np.ndarray, t_hit: np.ndarray, hit: np.ndarray,
        prim: np.ndarray, normals: np.ndarray,
    ) -> None:  # fmt: skip
        """Rays ``hit`` whose point lies within eps of an edge of its triangle: the triangle
        first by ``rank`` among it and its vertex neighbours holding the point, its normal."""
        tri = prim[hit]
        c = self.corners[tri]  # (N, 3, 3)
        p = origins[hit].astype(np.float64) + dirs[hit].astype(np.float64) * t_hit[hit,
                                                                                   None]  # fmt: skip
        e = np.roll(c, -1, axis=1) - c
        cr = np.cross(e, p[:, None, :] - c)
        dist2 = np.einsum("nkj,nkj->nk", cr, cr) / np.einsum("nkj,nkj->nk", e, e)
        near = np.flatnonzero((dist2 <= self.eps**2).any(axis=1))
        if len(near) == 0:
            return
        rays, tri, p = hit[near], tri[near], p[near]
        deg = self.vn_indptr[tri + 1] - self.vn_indptr[tri]
        count = deg + 1
        ray_of = np.repeat(np.arange(len(rays)), count)
        k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        pos = np.repeat(self.vn_indptr[tri], count) + k - 1
        cand = np.where(k == 0, np.repeat(tri, count),
                        self.vn[np.clip(pos, 0, max(len(self.vn) - 1, 0))])  # fmt: skip
        inside = self._holds(cand, p[ray_of]) | (k == 0)
        best = np.full(len(rays), np.iinfo(np.int64).max)
        np.minimum.at(best, ray_of[inside], self.rank[cand[inside]])
        chosen = self.by_rank[best]
        prim[rays] = chosen
        normals[rays] = self.unit_normal[chosen]

    def _holds(self, tri: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Bool (M,): is point p (M, 3) within eps of triangle tri (M,) (its plane, and inside
        its edges grown by eps)?"""
        c = self.corners[tri]
        n = self.unit_normal[tri].astype(np.float64)
        off = np.abs(np.einsum("mj,mj->m", n, p - c[:, 0]))
        e = np.roll(c, -1, axis=1) - c
        side = np.einsum("mkj,mj->mk", np.cross(e, p[:, None, :] - c), n)
        return (off <= self.eps) & (side >= -self.eps * np.linalg.norm(e, axis=2)).all(axis=1)

    def _settle(
        self, origins: np.ndarray, dirs: np.ndarray, t_hit: np.ndarray, rays: np.ndarray,
        tri: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        """The settled triangle of each ray in ``rays`` (hit triangles ``tri``, flagged)."""
        t = t_hit[rays].astype(np.float64)[:, None]
        p = origins[rays].astype(np.float64) + dirs[rays].astype(np.float64) * t
        deg = self.indptr[tri + 1] - self.indptr[tri]
        ray_of = np.repeat(np.arange(len(rays)), deg)
        first = np.cumsum(deg) - deg
        k = np.arange(deg.sum()) - np.repeat(first, deg)
        cand = self.neighbours[np.repeat(self.indptr[tri], deg) + k]
        a = self.axis[tri][ray_of]
        other = np.stack([np.where(a == 0, 1, 0), np.where(a == 2, 1, 2)], axis=1)
        q = np.take_along_axis(p[ray_of], other, axis=1)  # (M, 2) in the plane
        inside = (np.einsum("mkj,mj->mk", self.edge_n[cand], q) <= self.edge_c[cand]).all(1)
        # smallest (attribute, id), the hit triangle first among its attribute
        n_tri = len(self.attr)
        best = self.attr[tri] * (n_tri + 1)
        np.minimum.at(best, ray_of[inside], self.attr[cand[inside]] * (n_tri + 1) + 1
                      + cand[inside])  # fmt: skip
        rest = best % (n_tri + 1)
        return np.where(rest == 0, tri, rest - 1)
