"""Paint the street network into the ground rasters: road, parking strips, verges, sidewalks,
and the block interiors left for ``blocks.py``; plus the lane-marking quads.

Raw classes in the ground raster: 40 road, 44 parking, 48 sidewalk, 49 other-ground,
72 terrain. ``raised`` marks pixels on top of the curb (everything except road level:
road and on-street parking).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from perception.synth.mesh import SemanticMesh
from perception.synth.raster import RasterFrame
from perception.synth.streets import RoadNetwork, resample

__all__ = ["GroundLayers", "paint_ground", "offset_polyline", "marking_mesh", "trim_polyline"]

ROAD, PARKING, SIDEWALK, OTHER_GROUND, TERRAIN = 40, 44, 48, 49, 72


@dataclass
class GroundLayers:
    """Rasters (n, n) of the frame: ground raw class, raised level, block interior mask,
    distance to the curb (metres) and the nearest street's index."""

    ground: np.ndarray
    raised: np.ndarray
    block: np.ndarray
    curb_dist: np.ndarray
    owner: np.ndarray


def offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted ``offset`` metres to its left (negative: right)."""
    p = np.asarray(pts, np.float64)
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    return p + np.column_stack([-d[:, 1], d[:, 0]]) * offset


def trim_polyline(pts: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of a polyline from arc length ``start`` to ``length - end`` (may be empty)."""
    p = resample(pts, 0.5)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    keep = (s >= start) & (s <= s[-1] - end)
    return p[keep]


def _close(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """Morphological closing by a disc, via two distance transforms (fast for big radii)."""
    out = (mask == 0).astype(np.uint8)
    d = cv2.distanceTransform(out, cv2.DIST_L2, 5)
    dil = (d <= radius_px).astype(np.uint8)
    d2 = cv2.distanceTransform(dil, cv2.DIST_L2, 5)
    return (d2 > radius_px).astype(np.uint8) | mask


def paint_ground(net: RoadNetwork, frame: RasterFrame, corner_radius_m: float,
                 parking_width_m: float) -> GroundLayers:  # fmt: skip
    res = frame.res
    road = frame.zeros()
    for e in net.edges:
        frame.draw_polyline(road, e.pts, 1, 2 * e.road_hw)
    for node, rb in net.bulbs.items():
        frame.fill_disc(road, net.nodes[node], rb, 1)
    road = _close(road, corner_radius_m / res)
    park = frame.zeros()
    for e in net.edges:
        for side, sign in ((0, 1.0), (1, -1.0)):
            if not e.parking[side]:
                continue
            off = offset_polyline(e.pts, sign * (e.road_hw + parking_width_m / 2))
            seg = trim_polyline(off, net.clearance(e.a) + 4.0, net.clearance(e.b) + 4.0)
            if len(seg) >= 2:
                frame.draw_polyline(park, seg, 1, parking_width_m)
    park &= 1 - road
    low = (road | park).astype(bool)

    # Nearest street side on a coarse raster: its sidewalk and verge widths apply per pixel.
    cf = RasterFrame(frame.size_m, 0.5)
    lab = cf.zeros(np.int32)
    widths = [(0.0, 0.0)]
    for i, e in enumerate(net.edges):
        for side, sign in ((0, 1.0), (1, -1.0)):
            off = offset_polyline(e.pts, sign * (e.road_hw + 1.0))
            cf.draw_polyline(lab, off, len(widths), 1.0)
            widths.append((e.verge[side], e.sidewalk[side]))
        del i
    _, idx = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    near = lab[idx[0], idx[1]]
    wv = np.array([w[0] for w in widths], np.float32)[near]
    ws = np.array([w[1] for w in widths], np.float32)[near]
    owner_c = (near - 1) // 2
    n = frame.n
    wv = cv2.resize(wv, (n, n), interpolation=cv2.INTER_NEAREST)
    ws = cv2.resize(ws, (n, n), interpolation=cv2.INTER_NEAREST)
    owner = cv2.resize(owner_c.astype(np.int32), (n, n), interpolation=cv2.INTER_NEAREST)

    d0 = cv2.distanceTransform((~low).astype(np.uint8), cv2.DIST_L2, 5) * res
    ground = np.full(frame.shape, TERRAIN, np.uint8)
    ground[road.astype(bool)] = ROAD
    ground[park.astype(bool)] = PARKING
    verge = ~low & (d0 <= wv)
    walk = ~low & (d0 > wv) & (d0 <= wv + ws)
    ground[verge] = TERRAIN
    ground[walk] = SIDEWALK
    block = ~low & (d0 > wv + ws)
    return GroundLayers(ground, ~low, block, d0, owner)


def _stripe_quads(pts: np.ndarray, width: float, dash: float, gap: float) -> list[np.ndarray]:
    """Rectangles (4, 2) of a (dashed when gap > 0) stripe along a polyline."""
    p = resample(pts, 0.5)
    if len(p) < 2:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    out = []
    period = dash + gap if gap > 0 else None
    if period is None:
        runs = [(0.0, s[-1])]
    else:
        runs = [(a, min(a + dash, s[-1])) for a in np.arange(0.0, s[-1], period)]
    for a, b in runs:
        if b - a < 0.3:
            continue
        k = np.linspace(a, b, max(int((b - a) / 2.0), 1) + 1)
        q = np.column_stack([np.interp(k, s, p[:, 0]), np.interp(k, s, p[:, 1])])
        left = offset_polyline(q, width / 2) if len(q) >= 2 else q
        right = offset_polyline(q, -width / 2) if len(q) >= 2 else q
        for j in range(len(q) - 1):
            out.append(np.array([right[j], right[j + 1], left[j + 1], left[j]]))
    return out


def marking_mesh(net: RoadNetwork, rng: np.random.Generator, size_m: float,
                 z: float = 0.006) -> SemanticMesh:  # fmt: skip
    """Lane markings (raw 60) as flat quads just above the road: dashed centre lines on
    two-lane streets, a double solid line and dashed lane lines on four-lane streets, stop
    lines and zebra crossings at junctions of streets with sidewalks."""
    quads: list[np.ndarray] = []
    for e in net.edges:
        ca, cb = net.clearance(e.a), net.clearance(e.b)
        if net.degree(e.a) <= 2 and e.a not in net.bulbs:
            ca = 0.0
        if net.degree(e.b) <= 2 and e.b not in net.bulbs:
            cb = 0.0
        core = trim_polyline(e.pts, ca + 1.0, cb + 1.0)
        if len(core) < 3:
            continue
        if e.lanes >= 4:
            for off in (0.12, -0.12):
                quads += _stripe_quads(offset_polyline(core, off), 0.12, 0, 0)
            for off in (e.lane_w, -e.lane_w):
                quads += _stripe_quads(offset_polyline(core, off), 0.12, 3.0, 6.0)
        elif rng.random() < 0.85:
            quads += _stripe_quads(core, 0.12, 3.0, 6.0)
        # Zebra crossing and stop line at junction ends of streets with sidewalks.
        for node, at_start in ((e.a, True), (e.b, False)):
            if net.degree(node) < 3 or max(e.sidewalk) == 0 or rng.random() > 0.7:
                continue
            c = net.clearance(node)
            p = resample(e.pts if at_start else e.pts[::-1], 0.5)
            s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
            if s[-1] < c + 6:
                continue
            k = int(np.searchsorted(s, c - 1.0))
            pt, d = p[k], p[min(k + 2, len(p) - 1)] - p[k]
            d /= max(np.hypot(*d), 1e-9)
            nrm = np.array([-d[1], d[0]])
            hw = e.road_hw - 0.3
            for off in np.arange(-hw + 0.25, hw - 0.2, 1.0):
                c0 = pt + nrm * off
                quads.append(np.array([c0 - nrm * 0.25, c0 + nrm * 0.25,
                                       c0 + nrm * 0.25 + d * 3.0, c0 - nrm * 0.25 + d * 3.0]))  # fmt: skip
            sl = pt + d * 3.8
            quads.append(np.array([sl - nrm * hw, sl + nrm * hw, sl + nrm * hw + d * 0.4,
                                   sl - nrm * hw + d * 0.4]))  # fmt: skip
    if not quads:
        return SemanticMesh.empty()
    q = np.stack(quads)
    q = q[np.all((q >= 0) & (q <= size_m), axis=(1, 2))]
    if not len(q):
        return SemanticMesh.empty()
    # Orient every quad counter-clockwise (seen from above) so its face points up.
    area = 0.5 * np.sum(q[:, :, 0] * np.roll(q[:, :, 1], -1, 1) - q[:, :, 1] * np.roll(q[:, :, 0], -1, 1), 1)
    q[area < 0] = q[area < 0][:, ::-1]
    m = len(q)
    v = np.concatenate([q.reshape(-1, 2), np.full((m * 4, 1), z)], 1)
    k4 = np.arange(m)[:, None] * 4
    t = np.concatenate([k4 + [0, 1, 2], k4 + [0, 2, 3]])
    alb = np.clip(np.array([0.85, 0.85, 0.8]) * (1 + 0.05 * rng.standard_normal((len(t), 1))), 0, 1)
    return SemanticMesh(v, t, np.full(len(t), 60, np.uint16), np.zeros(len(t), np.uint16), alb)
