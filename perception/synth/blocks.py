"""Block contents: parcels along the street frontage with buildings, yards, driveways, fences
and hedges; parks, woods and parking lots; passages through blocks; street furniture (street
trees, lamp posts, signs, parked cars, people, bicycles).

Parcels are the Voronoi cells of frontage points (one every parcel width along each street
side, just inside the block), so lot lines run roughly perpendicular to the street and meet
back to back in the middle of the block, as in real towns. Land deeper than
``cfg.parcel_depth_m`` from the street ("back land", e.g. the world's margin) becomes wood,
field, gardens or (downtown) more buildings around courtyards.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from perception.synth.ground import (
    OTHER_GROUND,
    PARKING,
    SIDEWALK,
    TERRAIN,
    GroundLayers,
    offset_polyline,
    trim_polyline,
)
from perception.synth.objects import Scene, rect
from perception.synth.streets import RoadNetwork, resample

__all__ = ["fill_blocks", "street_furniture"]


_WALL_COLOURS = np.array(
    [[0.75, 0.7, 0.62], [0.65, 0.45, 0.35], [0.85, 0.83, 0.78], [0.55, 0.55, 0.58],
     [0.7, 0.6, 0.45], [0.6, 0.3, 0.25], [0.9, 0.88, 0.8], [0.45, 0.42, 0.4]],
    np.float32,
)  # fmt: skip


@dataclass
class Parcel:
    pid: int
    front: np.ndarray  # point on the front line (m)
    t: np.ndarray  # along the street
    n: np.ndarray  # into the block
    width: float
    edge: int


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _frontage_seeds(net: RoadNetwork, layers: GroundLayers, frame, cfg, rng) -> list[Parcel]:
    parcels: list[Parcel] = []
    block = layers.block
    for ei, e in enumerate(net.edges):
        for side, sign in ((0, 1.0), (1, -1.0)):
            park = 2.3 if e.parking[side] else 0.0
            off = e.road_hw + park + e.verge[side] + e.sidewalk[side] + 0.6
            line = offset_polyline(resample(e.pts, 0.5), sign * off)
            line = trim_polyline(line, net.clearance(e.a) + 2.0, net.clearance(e.b) + 2.0)
            if len(line) < 4:
                continue
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
            pos = _u(rng, cfg.parcel_width_m) * rng.uniform(0.2, 0.6)
            while pos < s[-1]:
                w = _u(rng, cfg.parcel_width_m)
                c = pos + 0.5 * w
                if c > s[-1]:
                    break
                k = int(np.searchsorted(s, c))
                k = min(max(k, 1), len(line) - 2)
                p = line[k]
                d = line[k + 1] - line[k - 1]
                d /= max(np.hypot(*d), 1e-9)
                nrm = sign * np.array([-d[1], d[0]])
                if frame.lookup(block, p[0], p[1]):
                    parcels.append(Parcel(len(parcels) + 1, p, d * sign, nrm, w, ei))
                pos += w
    return parcels


def _parcel_labels(parcels: list[Parcel], layers: GroundLayers, frame) -> np.ndarray:
    """(n, n) int32 parcel id per block pixel (0 outside blocks), nearest frontage point."""
    seeds = frame.zeros(np.int32)
    for p in parcels:
        r, c = frame.cell(p.front[0], p.front[1])
        seeds[r, c] = p.pid
    src = (seeds == 0).astype(np.uint8)
    _, lab = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(lab.max()) + 1, np.int32)
    lut[lab[seeds > 0]] = seeds[seeds > 0]
    out = lut[lab]
    out[~layers.block] = 0
    # A parcel must stay in the block of its own frontage point.
    blocks_lab = cv2.connectedComponents(layers.block.astype(np.uint8), connectivity=4)[1]
    seed_block = np.zeros(len(parcels) + 1, np.int32)
    for p in parcels:
        r, c = frame.cell(p.front[0], p.front[1])
        seed_block[p.pid] = blocks_lab[r, c]
    out[seed_block[out] != blocks_lab] = 0
    return out


def _contour_world(mask: np.ndarray, frame, off: tuple[int, int], eps_px: float) -> list[np.ndarray]:
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in cs:
        if len(c) < 8:
            continue
        s = cv2.approxPolyDP(c, eps_px, True).reshape(-1, 2).astype(np.float64)
        if len(s) >= 3:
            out.append(frame.to_world(s + off))
    return out


_MAX_STRIP_M = 3.0  # thickest single strip of a roadside thicket (m)


def _run_segments(a: np.ndarray, b: np.ndarray, ok_fn, step: float = 0.25,
                  min_len: float = 0.8) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """Split segment a-b into the runs where ``ok_fn(points)`` holds."""
    length = float(np.hypot(*(b - a)))
    n = max(int(length / step), 1)
    t = np.linspace(0.0, 1.0, n + 1)
    pts = a + np.outer(t, b - a)
    ok = ok_fn(pts)
    runs = []
    start = None
    for i, v in enumerate(ok):
        if v and start is None:
            start = i
        if (not v or i == n) and start is not None:
            end = i if v else i - 1
            if (end - start) * length / n >= min_len:
                runs.append((pts[start], pts[end]))
            start = None
    return runs


def _pieces(line: np.ndarray, rng: np.random.Generator, piece_m: tuple[float, float],
            gap_prob: float, gap_m: tuple[float, float]) -> Iterator[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    """Walk polyline ``line`` (N, 2) metres in pieces of ``piece_m`` (range) metres, each
    dropped with probability ``gap_prob`` and then followed by a gap of ``gap_m`` metres;
    yields the kept pieces' end points (a, b). Draws from ``rng`` between yields, so the
    caller's own draws for a piece come in the same order as if written inline."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    pos = 0.0
    while pos < s[-1] - 1.0:
        end = min(pos + rng.uniform(*piece_m), s[-1])
        if rng.random() >= gap_prob:
            yield (np.array([np.interp(pos, s, line[:, 0]), np.interp(pos, s, line[:, 1])]),
                   np.array([np.interp(end, s, line[:, 0]), np.interp(end, s, line[:, 1])]))  # fmt: skip
        else:
            end = min(pos + rng.uniform(*gap_m), s[-1])
        pos = end


class _BlockFiller:
    def __init__(self, net: RoadNetwork, layers: GroundLayers, scene: Scene, cfg, rng):
        self.net, self.layers, self.scene, self.cfg, self.rng = net, layers, scene, cfg, rng
        self.frame = scene.frame
        self.h = cfg.curb_height_m
        self.keepout = self.frame.zeros(np.uint8)  # gates, paths, passages: no fence here
        bd = cv2.distanceTransform(layers.block.astype(np.uint8), cv2.DIST_L2, 5)
        self.block_depth = bd * self.frame.res  # metres from the block's street edge

    # -- helpers ------------------------------------------------------------------------------
    def _ok_ground(self, pts: np.ndarray) -> np.ndarray:
        """Which points are free block ground (no object, gate or path) for a fence."""
        fr = self.frame
        r, c = fr.cell(pts[:, 0], pts[:, 1])
        ok = (self.scene.placement[r, c] == 0) & (self.keepout[r, c] == 0) & self.layers.block[r, c]
        return ok

    def _paint(self, poly: np.ndarray, cls: int, win: tuple[int, int, np.ndarray] | None = None) -> None:
        """Set the ground class under a polygon (inside blocks; with ``win`` = (row0, col0,
        mask crop) only where that mask is true)."""
        m = self.scene._poly_mask(poly)
        if m is None:
            return
        r0, c0, sub = m
        hh, ww = sub.shape
        sel = sub & self.layers.block[r0:r0 + hh, c0:c0 + ww]
        if win is not None:
            sel &= _window(win, r0, c0, hh, ww)
        self.layers.ground[r0:r0 + hh, c0:c0 + ww][sel] = cls

    def _tree_at(self, xy: np.ndarray, scale: float = 1.0,
                 crown_base_m: tuple[float, float] | None = None) -> bool:  # fmt: skip
        cfg, rng = self.cfg, self.rng
        crown = _u(rng, cfg.crown_radius_m) * scale
        if not self.scene.disc_free(xy, max(0.6 * crown, 0.8)):
            return False
        height = max(_u(rng, cfg.tree_height_m) * scale, 2.0 * crown + 1.5)
        self.scene.tree(xy, height, crown, self.h, conifer=rng.random() < cfg.conifer_prob,
                        crown_base_m=crown_base_m or cfg.crown_base_m)  # fmt: skip
        return True

    def _scatter(self, mask_sel: tuple[np.ndarray, np.ndarray], density: float, fn) -> None:
        """Call fn(xy) at random pixels of a selection; ``density`` per 100 m^2."""
        rows, cols = mask_sel
        if len(rows) == 0:
            return
        area = len(rows) * self.frame.res**2
        k = self.rng.poisson(density * area / 100.0)
        if k == 0:
            return
        pick = self.rng.integers(0, len(rows), k)
        uv = np.column_stack([cols[pick], rows[pick]]).astype(np.float64)
        uv += self.rng.uniform(-0.5, 0.5, uv.shape)
        for xy in self.frame.to_world(uv):
            fn(xy)

    # -- regions ------------------------------------------------------------------------------
    def wood(self, sel: tuple[np.ndarray, np.ndarray], density: float = 3.0) -> None:
        rng = self.rng
        self.layers.ground[sel] = TERRAIN
        cb = self.cfg.wood_crown_base_m
        self._scatter(sel, density, lambda xy: self._tree_at(xy, rng.uniform(0.8, 1.3), cb))
        # Thickets: woods are mostly undergrowth and low branches below the BEV ceiling, and
        # densest at their edge along the street.
        self._scatter(sel, self.cfg.undergrowth_density,
                      lambda xy: self._bush(xy, rng.uniform(1.3, 2.2)))  # fmt: skip
        self._edge_belt(sel)

    def park(self, sel: tuple[np.ndarray, np.ndarray]) -> None:
        self.layers.ground[sel] = TERRAIN
        self._scatter(sel, 0.4, lambda xy: self._tree_at(xy, self.rng.uniform(0.9, 1.4)))
        self._scatter(sel, 0.2, lambda xy: self._bush(xy, 1.0))
        self._edge_belt(sel)

    def _edge_belt(self, sel: tuple[np.ndarray, np.ndarray], depth_m: float = 4.0) -> None:
        """Shrubbery along the street edge of woods, parks and fields: a belt ``depth_m``
        deep, ``cfg.edge_shrub_density`` bushes per 100 m^2."""
        edge = self.block_depth[sel] < depth_m
        self._scatter((sel[0][edge], sel[1][edge]), self.cfg.edge_shrub_density,
                      lambda xy: self._bush(xy, 1.3))  # fmt: skip

    def _bush(self, xy: np.ndarray, scale: float = 1.0) -> bool:
        rng = self.rng
        r = _u(rng, self.cfg.bush_radius_m) * scale
        # Bushes may overlap each other (shrub beds and thickets merge), not solid objects.
        if not self.scene.disc_free(xy, 0.6 * r):
            return False
        self.scene.bush(xy, r, _u(rng, self.cfg.bush_height_m) * scale, self.h)
        return True

    def lot(self, sel, parcel: Parcel | None) -> None:
        """A parking lot: parking ground with rows of cars facing the street."""
        self.layers.ground[sel] = PARKING
        rng = self.rng
        rows, cols = sel
        if parcel is None or len(rows) == 0:
            return
        xy = self.frame.to_world(np.column_stack([cols, rows]).astype(np.float64))
        rel = xy - parcel.front
        u, v = rel @ parcel.t, rel @ parcel.n
        yaw = float(np.arctan2(parcel.n[1], parcel.n[0]))
        for vrow in np.arange(3.0, v.max() - 2.5, 7.5):
            for uu in np.arange(u.min() + 1.5, u.max() - 1.5, 2.6):
                if rng.random() < 0.6:
                    p = parcel.front + parcel.t * uu + parcel.n * (vrow + 2.4)
                    if self.frame.lookup(self.layers.ground, p[0], p[1]) == PARKING:
                        self.scene.vehicle(p, yaw + (np.pi if rng.random() < 0.5 else 0), self.h,
                                           "truck" if rng.random() < self.cfg.truck_share else "car")  # fmt: skip

    def passages(self) -> None:
        """Paved passages into some blocks (alleys): some run through, some end inside."""
        rng, fr = self.rng, self.frame
        p_pass = self.cfg.passage_prob
        for e in self.net.edges:
            if rng.random() > p_pass or e.length < 60:
                continue
            side = 1.0 if rng.random() < 0.5 else -1.0
            pts = resample(e.pts, 0.5)
            k = int(rng.uniform(0.3, 0.7) * (len(pts) - 1))
            d = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
            d /= max(np.hypot(*d), 1e-9)
            nrm = side * np.array([-d[1], d[0]])
            start = pts[k] + nrm * (e.road_hw + 1.0)
            through = rng.random() < 0.5
            width = rng.uniform(2.5, 4.5)
            # March into the block until leaving it (through) or up to a random depth.
            stop = rng.uniform(15.0, 35.0)
            inside_started = False
            end = None
            for dist in np.arange(0.0, 160.0, 0.5):
                q = start + nrm * dist
                if not (0 <= q[0] < fr.size_m and 0 <= q[1] < fr.size_m):
                    break
                inb = bool(fr.lookup(self.layers.block, q[0], q[1]))
                if inb and not inside_started:
                    inside_started = True
                    depth0 = dist
                if inside_started and not inb:
                    end = q
                    break
                if inside_started and not through and dist - depth0 > stop:
                    end = q
                    break
            if end is None or not inside_started:
                continue
            if through and np.hypot(*(end - start)) > 140:
                continue
            line = np.stack([start, end])
            m = fr.zeros(np.uint8)
            fr.draw_polyline(m, line, 1, width)
            sel = m.astype(bool) & self.layers.block
            self.layers.ground[sel] = OTHER_GROUND if rng.random() < 0.7 else SIDEWALK
            self.passage_mask |= sel

    # -- parcels ------------------------------------------------------------------------------
    def fill(self) -> None:
        cfg, rng, fr, layers = self.cfg, self.rng, self.frame, self.layers
        self.passage_mask = np.zeros(fr.shape, bool)
        blocks_lab_n, blocks_lab = cv2.connectedComponents(layers.block.astype(np.uint8), connectivity=4)
        self.passages()
        if cfg.roadside_veg_prob > 0:
            self.roadside_belts()
        parcels = _frontage_seeds(self.net, layers, fr, cfg, rng)
        plabel = _parcel_labels(parcels, layers, fr)
        deep = layers.block & (self.block_depth > cfg.parcel_depth_m)
        plabel[deep] = 0
        plabel[self.passage_mask] = 0
        # Whole-block styles: some blocks become parks or woods.
        block_style = {}
        for b in range(1, blocks_lab_n):
            r = rng.random()
            if r < cfg.wood_prob:
                block_style[b] = "wood"
            elif r < cfg.wood_prob + cfg.park_prob:
                block_style[b] = "park"
        objs = ndimage.find_objects(plabel)
        by_id = {p.pid: p for p in parcels}
        fence_done: set[tuple[int, int]] = set()
        for pid, sl in enumerate(objs, start=1):
            if sl is None or pid not in by_id:
                continue
            par = by_id[pid]
            sub = plabel[sl] == pid
            rows, cols = np.nonzero(sub)
            if len(rows) < 200:
                continue
            rows = rows + sl[0].start
            cols = cols + sl[1].start
            sel = (rows, cols)
            b = int(blocks_lab[rows[0], cols[0]])
            style = block_style.get(b)
            if style == "wood":
                self.wood(sel)
                continue
            if style == "park":
                self.park(sel)
                continue
            r = rng.random()
            if cfg.meadow_prob > 0 and r >= 1.0 - cfg.meadow_prob:
                self.meadow(sel)
                continue
            if r < cfg.lot_prob:
                shallow = self.block_depth[sel] <= 32.0
                lot_sel = (sel[0][shallow], sel[1][shallow])
                self.lot(lot_sel, par)
                rest = (sel[0][~shallow], sel[1][~shallow])
                self.layers.ground[rest] = TERRAIN
                self._scatter(rest, 1.0, lambda xy: self._tree_at(xy))
                continue
            self.parcel(par, sel, sl, sub, plabel, fence_done)
        # Back land and leftovers.
        left = layers.block & (plabel == 0) & ~self.passage_mask
        if left.any():
            k, lab = cv2.connectedComponents(left.astype(np.uint8), connectivity=4)
            for j, sl in enumerate(ndimage.find_objects(lab), start=1):
                if sl is None:
                    continue
                sub = lab[sl] == j
                rr, cc = np.nonzero(sub)
                sel = (rr + sl[0].start, cc + sl[1].start)
                r = rng.random()
                if r < cfg.backland_building_prob and len(rr) > 2000:
                    self.back_buildings(sel, sl, sub)
                elif r < cfg.backland_building_prob + cfg.backland_wood_prob:
                    self.wood(sel, density=2.5)
                else:
                    self.layers.ground[sel] = TERRAIN
                    self._scatter(sel, 0.3, lambda xy: self._tree_at(xy))
                    self._scatter(sel, self.cfg.field_shrub_density, lambda xy: self._bush(xy))
                    self._edge_belt(sel)
        if cfg.roadside_fence_prob > 0:
            # A child stream: the streets, parcels, buildings and thickets stay those of the
            # same world without fences (street furniture may give way to a fence).
            self.roadside_fences(rng.spawn(1)[0])

    def meadow(self, sel: tuple[np.ndarray, np.ndarray]) -> None:
        """Open grass land: terrain with a few shrubs and a lone tree here and there."""
        self.layers.ground[sel] = TERRAIN
        self._scatter(sel, self.cfg.field_shrub_density, lambda xy: self._bush(xy))
        self._scatter(sel, 0.05, lambda xy: self._tree_at(xy))

    def roadside_belts(self) -> None:
        """Continuous thickets along some street sides, right at the block's street edge (the
        hedgerows and shrub masses of real country and village roads): pieces 2-6 m long of
        varying height and depth, with an occasional gap (gates, field entrances)."""
        cfg, rng, net = self.cfg, self.rng, self.net
        colour = np.array([0.2, 0.4, 0.15])
        for e in net.edges:
            for side, sign in ((0, 1.0), (1, -1.0)):
                if rng.random() >= cfg.roadside_veg_prob:
                    continue
                park = 2.3 if e.parking[side] else 0.0
                depth = _u(rng, cfg.roadside_veg_depth_m)
                off = e.road_hw + park + e.verge[side] + e.sidewalk[side] + 0.35 + depth / 2
                line = offset_polyline(resample(e.pts, 0.5), sign * off)
                line = trim_polyline(line, net.clearance(e.a) + 3.0, net.clearance(e.b) + 3.0)
                if len(line) < 4:
                    continue
                for a, b in _pieces(line, rng, (2.0, 6.0), cfg.roadside_veg_gap_prob, (3.0, 8.0)):
                    t = depth * rng.uniform(0.75, 1.25)
                    hgt = _u(rng, cfg.roadside_veg_height_m)
                    tint = colour * rng.uniform(0.8, 1.2)
                    # A deep thicket is laid as parallel strips <= 3 m thick, each on its
                    # own free ground, so that its far side stops short of a road behind
                    # it (a bend, a junction) instead of standing on it.
                    n = max(1, int(np.ceil(t / _MAX_STRIP_M)))
                    d = b - a
                    normal = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
                    for k in range(n):
                        shift = normal * (t * ((k + 0.5) / n - 0.5))
                        for ra, rb in _run_segments(a + shift, b + shift, self._ok_ground,
                                                    min_len=0.8):  # fmt: skip
                            self.scene.wall(ra, rb, hgt, t / n, 70, tint, self.h)

    def roadside_fences(self, rng: np.random.Generator) -> None:
        """Fences and guard rails right behind the kerb along some street sides (real country
        and village roads are lined by them: in SemanticKITTI sequence 10 a fifth of the
        non-road cells within 1 m of the road are fence): pieces 3-12 m long with an occasional
        gap, 0.2-0.5 m behind the kerb, stopping at driveways, paths, junctions and objects."""
        cfg, net, fr = self.cfg, self.net, self.frame
        raised = self.layers.raised
        for e in net.edges:
            for side, sign in ((0, 1.0), (1, -1.0)):
                if rng.random() >= cfg.roadside_fence_prob:
                    continue
                curb = e.road_hw + (2.3 if e.parking[side] else 0.0)
                inset = rng.uniform(0.2, 0.5)
                # Driveways and front paths start at the block's edge: probe there as well.
                to_block = max(e.verge[side] + e.sidewalk[side] - inset, 0.0) + 0.6
                line = offset_polyline(resample(e.pts, 0.5), sign * (curb + inset))
                line = trim_polyline(line, net.clearance(e.a) + 2.0, net.clearance(e.b) + 2.0)
                if len(line) < 4:
                    continue
                height = _u(rng, cfg.roadside_fence_height_m)
                colour = np.array([0.62, 0.62, 0.64]) * rng.uniform(0.7, 1.2)

                def ok(pts: np.ndarray, sign: float = sign, to_block: float = to_block) -> np.ndarray:
                    d = pts[-1] - pts[0]
                    out = sign * np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
                    r, c = fr.cell(pts[:, 0], pts[:, 1])
                    rr, cc = fr.cell(pts[:, 0] + out[0] * to_block, pts[:, 1] + out[1] * to_block)
                    return (raised[r, c] & (self.scene.placement[r, c] == 0)
                            & (self.keepout[r, c] == 0) & (self.keepout[rr, cc] == 0)
                            & ~self.passage_mask[rr, cc])  # fmt: skip

                for a, b in _pieces(line, rng, (3.0, 12.0), cfg.roadside_fence_gap_prob, (2.0, 6.0)):
                    for ra, rb in _run_segments(a, b, ok, min_len=1.5):
                        self.scene.wall(ra, rb, height, 0.1, 51, colour, self.h)

    def back_buildings(self, sel, sl, sub: np.ndarray) -> None:
        """Deep land downtown: large buildings around paved courtyards."""
        rng, fr = self.rng, self.frame
        self.layers.ground[sel] = OTHER_GROUND
        inner = cv2.erode(sub.astype(np.uint8), np.ones((31, 31), np.uint8))
        # Courtyards: punch a few holes by keeping only cells of a coarse random checker.
        polys = _contour_world(inner, fr, (sl[1].start, sl[0].start), 2.0)
        for poly in polys:
            if abs(_area(poly)) < 60:
                continue
            colour = _WALL_COLOURS[int(rng.integers(len(_WALL_COLOURS)))] * rng.uniform(0.85, 1.1)
            self.scene.building(poly, _u(rng, self.cfg.building_height_m), colour, base_z=self.h)
        self._scatter(sel, 0.1, lambda xy: self._tree_at(xy))

    def parcel(self, par: Parcel, sel, sl, sub: np.ndarray, plabel: np.ndarray,
               fence_done: set[tuple[int, int]]) -> None:  # fmt: skip
        cfg, rng, fr, scene, h = self.cfg, self.rng, self.frame, self.scene, self.h
        paved = rng.random() < cfg.paved_yard_prob
        self.layers.ground[sel] = OTHER_GROUND if paved else TERRAIN
        win = (sl[0].start, sl[1].start, sub)
        yaw = float(np.arctan2(par.t[1], par.t[0]))
        xy_all = fr.to_world(np.column_stack([sel[1], sel[0]]).astype(np.float64))
        rel = xy_all - par.front
        v = rel @ par.n
        depth = float(np.percentile(v, 95)) if len(v) else 0.0
        setback = _u(rng, cfg.setback_m)
        bdepth = min(_u(rng, cfg.building_depth_m), depth - setback - 2.0)
        building_poly = None
        height = _u(rng, cfg.building_height_m)
        colour = _WALL_COLOURS[int(rng.integers(len(_WALL_COLOURS)))] * rng.uniform(0.85, 1.1)
        has_building = rng.random() < cfg.building_prob and bdepth >= 5.0
        attached = has_building and rng.random() < cfg.attached_prob
        drive_u = None
        if has_building and attached:
            bd = self.block_depth[sl]
            sub_m = sub & (bd >= setback) & (bd <= setback + bdepth) & (self.scene.placement[sl] == 0)
            sub_m &= ~self.passage_mask[sl]
            polys = _contour_world(sub_m, fr, (sl[1].start, sl[0].start), 1.5)
            polys = [p for p in polys if abs(_area(p)) > 25.0]
            if polys:
                for poly in polys:
                    scene.building(poly, height * rng.uniform(0.9, 1.1), colour, base_z=h)
                building_poly = polys[0]
        elif has_building:
            pw = par.width
            for _ in range(4):
                bw = min(_u(rng, cfg.building_width_frac) * pw, pw - 3.0)
                if bw < 6.0:
                    break
                shift = rng.uniform(-0.5, 0.5) * max(pw - bw - 3.0, 0.0)
                c = par.front + par.t * shift + par.n * (setback + bdepth / 2)
                poly = rect(c, bw, bdepth, yaw)
                if rng.random() < 0.35:  # L-shaped house: add a wing at the back
                    wing_c = c + par.n * (bdepth / 2 + 2.5) + par.t * (bw / 4) * (1 if rng.random() < 0.5 else -1)
                    wing = rect(wing_c, bw / 2, 5.0, yaw)
                else:
                    wing = None
                if self._inside(poly, win) and scene.is_free(poly):
                    scene.building(poly, height, colour, base_z=h)
                    if wing is not None and self._inside(wing, win) and scene.is_free(wing):
                        scene.building(wing, max(height * 0.7, 3.0), colour * 0.95, base_z=h)
                    building_poly = poly
                    # Driveway beside the house (the wider side).
                    left_room = pw / 2 - (shift + bw / 2)
                    right_room = (shift - bw / 2) + pw / 2
                    if max(left_room, right_room) >= 3.5:
                        drive_u = (shift + bw / 2 + 1.7) if left_room >= right_room else (shift - bw / 2 - 1.7)
                    break
                setback *= 0.7
                bdepth *= 0.85
        # Driveway (parking / other-ground) from the street to beside the house.
        if drive_u is not None:
            dlen = setback + bdepth * 0.6
            dc = par.front + par.t * drive_u + par.n * (dlen / 2 - 0.6)
            dpoly = rect(dc, dlen + 1.2, 3.0, float(np.arctan2(par.n[1], par.n[0])))
            self._paint(dpoly, OTHER_GROUND if rng.random() < 0.5 else PARKING, win)
            fr.fill_polygon(self.keepout, dpoly, 1)
            if rng.random() < cfg.driveway_car_prob:
                cp = par.front + par.t * drive_u + par.n * (2.8 + rng.uniform(0, max(dlen - 5.6, 0)))
                scene.vehicle(cp, float(np.arctan2(par.n[1], par.n[0])) + (np.pi if rng.random() < 0.5 else 0),
                              h, "car")  # fmt: skip
        if building_poly is not None and setback > 1.0:
            # Path from the front door to the sidewalk.
            pc = par.front + par.n * (setback / 2 - 0.3) + par.t * rng.uniform(-1.0, 1.0)
            ppoly = rect(pc, setback + 0.6, 1.3, float(np.arctan2(par.n[1], par.n[0])))
            self._paint(ppoly, SIDEWALK if rng.random() < 0.5 else OTHER_GROUND, win)
            fr.fill_polygon(self.keepout, ppoly, 1)
        # Lot lines: front hedge / fence, side and back fences.
        self._lot_lines(par, sl, sub, plabel, fence_done)
        # Yard vegetation.
        yard = sub & (self.scene.placement[sl] == 0) & (self.keepout[sl] == 0)
        yr, yc = np.nonzero(yard)
        ys = (yr + sl[0].start, yc + sl[1].start)
        # Shrubbery in the front garden and along the lot's street edge.
        front = self.block_depth[ys] < max(setback, 3.0)
        self._scatter((ys[0][front], ys[1][front]), cfg.front_shrub_density,
                      lambda xy: self._bush(xy, 1.2))  # fmt: skip
        self._scatter(ys, cfg.yard_tree_density, lambda xy: self._tree_at(xy))
        self._scatter(ys, cfg.bush_density, lambda xy: self._bush(xy))

    def _inside(self, poly: np.ndarray, win: tuple[int, int, np.ndarray]) -> bool:
        m = self.scene._poly_mask(poly)
        if m is None:
            return False
        r0, c0, sub = m
        hh, ww = sub.shape
        ok = _window(win, r0, c0, hh, ww) & ~self.passage_mask[r0:r0 + hh, c0:c0 + ww]
        return bool(np.all(ok[sub]))

    def _lot_lines(self, par: Parcel, sl, sub: np.ndarray, plabel: np.ndarray,
                   fence_done: set[tuple[int, int]]) -> None:  # fmt: skip
        cfg, rng, fr, scene, h = self.cfg, self.rng, self.frame, self.scene, self.h
        pad = 2
        r0, c0 = max(sl[0].start - pad, 0), max(sl[1].start - pad, 0)
        r1, c1 = min(sl[0].stop + pad, fr.n), min(sl[1].stop + pad, fr.n)
        m = plabel[r0:r1, c0:c1] == par.pid
        polys = _contour_world(m, fr, (c0, r0), 3.0)
        if not polys:
            return
        front_kind = rng.random()
        if front_kind < cfg.hedge_prob:
            front = "hedge"
        elif front_kind < cfg.hedge_prob + cfg.front_fence_prob:
            front = "fence"
        else:
            front = None
        side_fence = rng.random() < cfg.side_fence_prob
        fence_h = rng.uniform(1.0, 1.8)
        fence_col = np.array([0.55, 0.45, 0.35]) * rng.uniform(0.6, 1.4)
        hedge_h = _u(rng, cfg.hedge_height_m)
        hedge_t = _u(rng, cfg.hedge_thickness_m)
        for poly in polys:
            if _area(poly) < 0:
                poly = poly[::-1]
            for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
                d = b - a
                ln = float(np.hypot(*d))
                if ln < 1.0:
                    continue
                out_n = np.array([d[1], -d[0]]) / ln  # CCW polygon: outward is to the right
                mid = 0.5 * (a + b)
                probe = mid + out_n * 0.6
                if not (0 <= probe[0] < fr.size_m and 0 <= probe[1] < fr.size_m):
                    continue
                other = int(fr.lookup(plabel, probe[0], probe[1]))
                in_block = bool(fr.lookup(self.layers.block, probe[0], probe[1]))
                if not in_block:
                    if front is None:
                        continue
                    inset = 0.4 if front == "fence" else 0.2 + hedge_t / 2
                    aa, bb = a - out_n * inset, b - out_n * inset
                    for ra, rb in _run_segments(aa, bb, self._ok_ground):
                        if front == "hedge":
                            scene.wall(ra, rb, hedge_h, hedge_t, 70,
                                       np.array([0.2, 0.42, 0.15]) * rng.uniform(0.8, 1.2), h)  # fmt: skip
                        else:
                            scene.wall(ra, rb, rng.uniform(0.8, 1.3), 0.08, 51, fence_col, h)
                    continue
                if other == par.pid or not side_fence:
                    continue
                key = (min(other, par.pid), max(other, par.pid))
                if key in fence_done:
                    continue
                fence_done.add(key)
                if rng.random() < cfg.side_hedge_share:  # a hedge instead of a fence
                    for ra, rb in _run_segments(a, b, self._ok_ground):
                        scene.wall(ra, rb, hedge_h, hedge_t, 70,
                                   np.array([0.2, 0.42, 0.15]) * rng.uniform(0.8, 1.2), h)  # fmt: skip
                else:
                    for ra, rb in _run_segments(a, b, self._ok_ground):
                        scene.wall(ra, rb, fence_h, 0.08, 51, fence_col, h)


def _window(win: tuple[int, int, np.ndarray], r0: int, c0: int, hh: int, ww: int) -> np.ndarray:
    """The part of a window mask (row0, col0, crop) under the box (r0, c0, hh, ww); False
    where the box leaves the window."""
    wr, wc, wm = win
    out = np.zeros((hh, ww), bool)
    a0, b0 = max(r0, wr), max(c0, wc)
    a1, b1 = min(r0 + hh, wr + wm.shape[0]), min(c0 + ww, wc + wm.shape[1])
    if a1 > a0 and b1 > b0:
        out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = wm[a0 - wr:a1 - wr, b0 - wc:b1 - wc]
    return out


def _area(p: np.ndarray) -> float:
    return 0.5 * float(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))


def fill_blocks(net: RoadNetwork, layers: GroundLayers, scene: Scene, cfg, rng: np.random.Generator) -> None:
    """Fill every block of ``layers`` (in place: ground classes) and add objects to ``scene``."""
    _BlockFiller(net, layers, scene, cfg, rng).fill()


def street_furniture(net: RoadNetwork, layers: GroundLayers, scene: Scene, cfg,
                     rng: np.random.Generator) -> None:  # fmt: skip
    """Street trees, lamp posts, signs at junctions, parked cars, people and bicycles."""
    fr = scene.frame
    h = cfg.curb_height_m
    g = layers.ground
    for e in net.edges:
        for side, sign in ((0, 1.0), (1, -1.0)):
            park = 2.3 if e.parking[side] else 0.0
            curb = e.road_hw + park
            base = resample(e.pts, 0.5)
            ca, cb = net.clearance(e.a) + 3.0, net.clearance(e.b) + 3.0
            # Parked cars in the parking strip.
            if park:
                line = trim_polyline(offset_polyline(base, sign * (e.road_hw + park / 2)), ca + 2, cb + 2)
                _along(line, lambda p, d, sign=sign: _park(scene, p, d, sign, cfg, rng), rng,
                       lambda: rng.uniform(5.0, 7.0))  # fmt: skip
            # Street trees on the verge, or in pits on wide sidewalks.
            vw, sw = e.verge[side], e.sidewalk[side]
            if rng.random() < cfg.street_tree_prob and (vw >= 1.2 or sw >= 3.0):
                off = curb + (vw / 2 if vw >= 1.2 else vw + 0.9)
                line = trim_polyline(offset_polyline(base, sign * off), ca + 4, cb + 4)
                spacing = _u(rng, cfg.street_tree_spacing_m)
                crown = _u(rng, cfg.crown_radius_m)
                height = _u(rng, cfg.tree_height_m)

                def plant(p, d, crown=crown, height=height):
                    if fr.lookup(g, p[0], p[1]) in (TERRAIN, SIDEWALK) and scene.disc_free(p, 0.6):
                        scene.tree(p, height * rng.uniform(0.85, 1.15), crown * rng.uniform(0.85, 1.15), h,
                                   crown_base_m=cfg.street_crown_base_m)  # fmt: skip

                _along(line, plant, rng, lambda spacing=spacing: spacing * rng.uniform(0.9, 1.1))
            # Lamp posts at the curb, every so often.
            if side == int(rng.random() < 0.5) or rng.random() < 0.3:
                line = trim_polyline(offset_polyline(base, sign * (curb + 0.5)), ca, cb)

                def lamp(p, d, sign=sign):
                    if fr.lookup(layers.raised, p[0], p[1]) and scene.disc_free(p, 0.3):
                        to_road = -sign * np.array([-d[1], d[0]])
                        scene.pole(p, rng.uniform(6.0, 9.0), h, lamp_dir=to_road)

                _along(line, lamp, rng, lambda: _u(rng, cfg.pole_spacing_m))
            # People and bicycles on the sidewalk.
            if sw > 0:
                line = trim_polyline(offset_polyline(base, sign * (curb + vw + sw / 2)), ca, cb)
                if len(line) >= 2:
                    length = len(line) * 0.5
                    for _ in range(rng.poisson(cfg.person_rate * length)):
                        p = line[int(rng.integers(len(line)))]
                        if fr.lookup(g, p[0], p[1]) == SIDEWALK:
                            scene.person(p + rng.normal(0, 0.3, 2), h)
                    for _ in range(rng.poisson(cfg.bicycle_rate * length)):
                        k = int(rng.integers(1, len(line) - 1)) if len(line) > 2 else 0
                        p = line[k]
                        d = line[min(k + 1, len(line) - 1)] - line[max(k - 1, 0)]
                        if fr.lookup(g, p[0], p[1]) == SIDEWALK:
                            scene.bicycle(p, float(np.arctan2(d[1], d[0])), h)
    # Signs on the right of each street end that arrives at a junction.
    for ni in range(len(net.nodes)):
        inc = net.incident(ni)
        if len(inc) < 3:
            continue
        for ei, leaves in inc:
            if rng.random() > cfg.sign_prob:
                continue
            e = net.edges[ei]
            p = resample(e.pts if leaves else e.pts[::-1], 0.5)
            c = net.clearance(ni) + 1.5
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
            if s[-1] < c + 2:
                continue
            k = int(np.searchsorted(s, c))
            d = p[min(k + 1, len(p) - 1)] - p[k]
            d /= max(np.hypot(*d), 1e-9)  # pointing away from the node
            # A driver arriving travels -d; their right is -d rotated clockwise = left of d.
            left_of_d = np.array([-d[1], d[0]])
            side_park = 2.3 if e.parking[0 if leaves else 1] else 0.0
            q = p[k] + left_of_d * (e.road_hw + side_park + 0.6)
            if fr.lookup(layers.raised, q[0], q[1]) and scene.disc_free(q, 0.3):
                scene.pole(q, rng.uniform(2.4, 3.2), h, sign=True, sign_yaw=float(np.arctan2(d[1], d[0])))


def _along(line: np.ndarray, fn, rng: np.random.Generator, spacing_fn) -> None:
    if len(line) < 3:
        return
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    pos = spacing_fn() * rng.uniform(0.1, 0.9)
    while pos < s[-1]:
        k = min(int(np.searchsorted(s, pos)), len(line) - 2)
        d = line[k + 1] - line[k]
        d = d / max(np.hypot(*d), 1e-9)
        fn(line[k], d)
        pos += spacing_fn()


def _park(scene: Scene, p: np.ndarray, d: np.ndarray, sign: float, cfg, rng) -> None:
    if rng.random() > cfg.parked_car_rate:
        return
    yaw = float(np.arctan2(d[1], d[0]))
    kind = "truck" if rng.random() < cfg.truck_share else "car"
    scene.vehicle(p, yaw if sign < 0 else yaw + np.pi, 0.0, kind)
