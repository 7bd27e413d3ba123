"""The world's 2-D rasters (ground classes, raised level, top-down truth) and their meshing.

A ``RasterFrame`` maps world metres (x east, y north) to pixels of a square raster of side
``size_m`` at ``res`` metres: ``col = floor(x / res)``, ``row = floor((size_m - y) / res)``
(north up, like a map). Drawing helpers take world coordinates and use OpenCV with sub-pixel
precision.

The ground mesh is made from the ground raster, so the lidar sees exactly what the truth BEV
says: every connected region of one class and level becomes one polygon with holes. Regions
are grown by one pixel into their neighbours first, so adjacent polygons overlap instead of
leaving cracks. A curb wall runs along every edge of the raised level.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.synth.mesh import SemanticMesh, flat_polygon, quad

__all__ = ["RasterFrame", "ground_mesh"]

_SHIFT = 4  # OpenCV fixed-point bits for sub-pixel drawing
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class RasterFrame:
    """Square world raster: side ``size_m`` metres, ``res`` metres per pixel."""

    size_m: float
    res: float

    @property
    def n(self) -> int:
        return int(round(self.size_m / self.res))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    def zeros(self, dtype: type = np.uint8) -> np.ndarray:
        return np.zeros(self.shape, dtype)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) metres -> continuous pixel coords (..., 2) as (u = col, v = row),
        integer values at pixel centres (OpenCV's drawing convention)."""
        xy = np.asarray(xy, np.float64)
        u = xy[..., 0] / self.res - 0.5
        v = (self.size_m - xy[..., 1]) / self.res - 0.5
        return np.stack([u, v], axis=-1)

    def to_world(self, uv: np.ndarray) -> np.ndarray:
        """Continuous pixel coords (..., 2) (u = col, v = row) -> world metres (..., 2)."""
        uv = np.asarray(uv, np.float64)
        x = (uv[..., 0] + 0.5) * self.res
        y = self.size_m - (uv[..., 1] + 0.5) * self.res
        return np.stack([x, y], axis=-1)

    def cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World metres -> integer (row, col), clipped into the raster."""
        col = np.floor(np.asarray(x, np.float64) / self.res).astype(np.int64)
        row = np.floor((self.size_m - np.asarray(y, np.float64)) / self.res).astype(np.int64)
        return np.clip(row, 0, self.n - 1), np.clip(col, 0, self.n - 1)

    def lookup(self, img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Raster values at world points (clipped to the raster's edge)."""
        r, c = self.cell(x, y)
        return img[r, c]

    def _fixed(self, xy: np.ndarray) -> np.ndarray:
        return np.round(self.to_px(xy) * _ONE).astype(np.int32).reshape(-1, 1, 2)

    def fill_polygon(self, img: np.ndarray, xy: np.ndarray, value: int) -> None:
        """Fill a world polygon (N, 2) in place (pixel centres inside are set)."""
        cv2.fillPoly(img, [self._fixed(xy)], int(value), lineType=cv2.LINE_8, shift=_SHIFT)

    def fill_polygons(self, img: np.ndarray, polys: list[np.ndarray], value: int) -> None:
        if polys:
            cv2.fillPoly(img, [self._fixed(p) for p in polys], int(value), cv2.LINE_8,
                         shift=_SHIFT)  # fmt: skip

    def draw_polyline(self, img: np.ndarray, xy: np.ndarray, value: int, width_m: float,
                      closed: bool = False) -> None:  # fmt: skip
        """Thick polyline of total width ``width_m`` with round joints and caps (a buffer of
        the centre line by ``width_m / 2``)."""
        px = self.to_px(np.asarray(xy, np.float64))
        r = 0.5 * width_m / self.res
        if r < 1.5:
            t = max(1, int(round(2 * r)))
            cv2.polylines(img, [self._fixed(xy)], closed, int(value), t, cv2.LINE_8,
                          shift=_SHIFT)  # fmt: skip
            return
        # cv2 thick lines take an integer thickness; draw segments as quads + discs instead, so
        # the width is exact to a sub-pixel.
        pts = px if not closed else np.concatenate([px, px[:1]])
        d = np.diff(pts, axis=0)
        ln = np.hypot(d[:, 0], d[:, 1])
        ok = ln > 1e-9
        nrm = np.zeros_like(d)
        nrm[ok] = np.stack([-d[ok, 1], d[ok, 0]], -1) / ln[ok, None] * r
        a, b = pts[:-1], pts[1:]
        quads = np.stack([a + nrm, b + nrm, b - nrm, a - nrm], 1)[ok]
        if len(quads):
            q = np.round(quads * _ONE).astype(np.int32)
            cv2.fillPoly(img, list(q.reshape(-1, 4, 1, 2)), int(value), cv2.LINE_8, shift=_SHIFT)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in np.round(p * _ONE)), int(round(r * _ONE)),
                       int(value), -1, cv2.LINE_8, shift=_SHIFT)  # fmt: skip

    def fill_disc(self, img: np.ndarray, center: np.ndarray, radius_m: float, value: int) -> None:
        p = self.to_px(np.asarray(center, np.float64))
        r = max(radius_m / self.res, 0.5)
        cv2.circle(img, (int(round(p[0] * _ONE)), int(round(p[1] * _ONE))), int(round(r * _ONE)),
                   int(value), -1, cv2.LINE_8, shift=_SHIFT)  # fmt: skip


def _rings(mask: np.ndarray, eps_px: float, min_area_px: float = 3.0
           ) -> list[tuple[np.ndarray, list[np.ndarray]]]:  # fmt: skip
    """Outlines of the blobs in a binary image: [(outer (N, 2) pixel coords, [holes])]."""
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hier is None:
        return []
    simp: list[np.ndarray | None] = []
    for c in contours:
        s = cv2.approxPolyDP(c, eps_px, True).reshape(-1, 2).astype(np.float64)
        ok = len(s) >= 3 and abs(cv2.contourArea(s.astype(np.float32))) >= min_area_px
        simp.append(s if ok else None)
    out: dict[int, tuple[np.ndarray, list[np.ndarray]]] = {}
    for i, h in enumerate(hier[0]):
        ring = simp[i]
        if h[3] < 0 and ring is not None:
            out[i] = (ring, [])
    for i, h in enumerate(hier[0]):
        ring = simp[i]
        if h[3] >= 0 and ring is not None and h[3] in out:
            out[h[3]][1].append(ring)
    return list(out.values())


def _all_rings(mask: np.ndarray, eps_px: float) -> list[tuple[np.ndarray, bool]]:
    """Every boundary ring (outer and hole) of a binary image: (pixel coords (N, 2), is_hole)."""
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = []
    if hier is None:
        return out
    for c, h in zip(contours, hier[0], strict=True):
        if len(c) < 3:
            continue
        s = cv2.approxPolyDP(c, eps_px, True).reshape(-1, 2).astype(np.float64)
        if len(s) >= 3:
            out.append((s, h[3] >= 0))
    return out


def ground_mesh(ground: np.ndarray, raised: np.ndarray, frame: RasterFrame, curb_m: float,
                albedo: dict[int, tuple[float, float, float]], base_cls: int = 40,
                eps_px: float = 1.0, rng: np.random.Generator | None = None) -> SemanticMesh:  # fmt: skip
    """Mesh of the ground raster.

    ground (n, n) uint8 raw class per pixel (0 = nothing); raised (n, n) bool: the pixel sits
    at ``curb_m`` instead of 0 (sidewalks, lawns, ...). Every connected (class, level) region
    becomes one polygon with holes. Regions grow by one pixel first (road-level ones under the
    curb too), so neighbours overlap instead of leaving cracks; a base plane of ``base_cls``
    just below z = 0 catches any ray that still slips through. Curb walls face the road.
    ``albedo`` maps raw class -> RGB; each region gets a small random tint.
    """
    gen = rng if rng is not None else np.random.default_rng(0)
    s = frame.size_m
    zb = -0.02
    meshes: list[SemanticMesh] = [
        quad(np.array([[0, 0, zb], [s, 0, zb], [s, s, zb], [0, s, zb]], np.float32), base_cls,
             albedo=albedo.get(base_cls, (0.3, 0.3, 0.3)))  # fmt: skip
    ]
    n = frame.n
    kernel = np.ones((3, 3), np.uint8)
    for level in (False, True):
        lvl = raised == level
        lvl_u8 = lvl.astype(np.uint8)
        z = curb_m if level else 0.0
        for c in np.unique(ground[lvl]):
            c = int(c)
            if c == 0:
                continue
            m: np.ndarray = cv2.dilate(((ground == c) & lvl).astype(np.uint8), kernel)
            if level:
                m &= lvl_u8
            k, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
            for j in range(1, k):
                x0, y0, w, h, area = stats[j]
                if area < 4:
                    continue
                x0, y0 = max(x0 - 1, 0), max(y0 - 1, 0)
                x1, y1 = min(x0 + w + 3, n), min(y0 + h + 3, n)
                crop = (lab[y0:y1, x0:x1] == j).astype(np.uint8)
                for outer, holes in _rings(crop, eps_px):
                    xy = frame.to_world(outer + (x0, y0))
                    hs = [frame.to_world(hh + (x0, y0)) for hh in holes]
                    base = np.asarray(albedo.get(c, (0.5, 0.5, 0.5)), np.float32)
                    tint = np.clip(base * (1 + 0.08 * gen.standard_normal()), 0, 1)
                    meshes.append(flat_polygon(xy, z, c, 0, tint, holes=hs))
    # Curb walls along the raised level's edges, facing down-level.
    walls = []
    wall_cls = []
    for ring, is_hole in _all_rings(raised.astype(np.uint8), eps_px):
        xy = frame.to_world(ring)
        area = 0.5 * float(np.dot(xy[:, 0], np.roll(xy[:, 1], -1))
                           - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))  # fmt: skip
        if (area < 0) != is_hole:  # outer rings CCW, holes CW: walls then face outwards
            xy = xy[::-1]
        a, b = xy, np.roll(xy, -1, axis=0)
        walls.append(np.stack([a, b], 1))
        mid = frame.to_px(0.5 * (a + b))
        r = np.clip(np.round(mid[:, 1]).astype(int), 0, n - 1)
        cc = np.clip(np.round(mid[:, 0]).astype(int), 0, n - 1)
        wc = ground[r, cc]
        wall_cls.append(np.where(wc == 0, 48, wc))
    if walls:
        seg = np.concatenate(walls)
        wcls = np.concatenate(wall_cls).astype(np.uint16)
        n_seg = len(seg)
        lo, hi = -0.02, curb_m + 0.001
        v = np.zeros((n_seg, 4, 3), np.float64)
        v[:, 0, :2], v[:, 1, :2], v[:, 2, :2], v[:, 3, :2] = seg[:, 0], seg[:, 1], seg[:, 1], seg[:, 0]
        v[:, :2, 2], v[:, 2:, 2] = lo, hi
        k4 = np.arange(n_seg)[:, None] * 4
        t = np.concatenate([k4 + [0, 1, 2], k4 + [0, 2, 3]])
        tc = np.concatenate([wcls, wcls])
        alb = np.array([albedo.get(int(c), (0.6, 0.6, 0.6)) for c in tc], np.float32) * 0.85
        meshes.append(SemanticMesh(v.reshape(-1, 3), t, tc, np.zeros(len(t), np.uint16), alb))
    return SemanticMesh.concat(meshes)
