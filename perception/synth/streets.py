"""The street network: a jittered grid of nodes joined by straight or bowed streets, with
dropped links (T-junctions, bends), cul-de-sac spurs, and the routes a car drives on it.

Everything is in world metres (x east, y north). A street is an ``Edge`` whose centre line
``pts`` runs from node ``a`` to node ``b``; its cross-section (outwards from the centre) is
lanes, an optional parking strip per side, the curb, an optional verge and an optional
sidewalk. Dead ends carry a turning bulb (``RoadNetwork.bulbs``) so a car can U-turn there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

__all__ = ["Edge", "RoadNetwork", "generate_network", "plan_route", "StreetStyle"]


@dataclass(frozen=True)
class StreetStyle:
    """The street-network part of the world style (a view of ``WorldConfig``)."""

    block_m: tuple[float, float] = (90.0, 140.0)
    jitter_m: float = 8.0
    drop_prob: float = 0.2
    curve_prob: float = 0.3
    curve_frac: float = 0.12
    culdesac_prob: float = 0.15
    culdesac_len_m: tuple[float, float] = (30.0, 60.0)
    bulb_radius_m: tuple[float, float] = (11.5, 14.0)
    lane_width_m: tuple[float, float] = (3.0, 3.6)
    four_lane_prob: float = 0.1
    parking_prob: float = 0.3
    parking_width_m: float = 2.3
    sidewalk_prob: float = 0.8
    sidewalk_width_m: tuple[float, float] = (1.5, 3.0)
    verge_prob: float = 0.4
    verge_width_m: tuple[float, float] = (1.0, 3.5)
    margin_m: float = 45.0
    # "grid": a jittered, rotated grid (right-angle junctions). "organic": junctions scattered
    # like villages grow, joined by a pruned Delaunay triangulation, so streets meet at oblique
    # angles (at least ``min_junction_deg`` apart) and run in every direction.
    layout: str = "grid"
    min_junction_deg: float = 35.0
    s_curve_prob: float = 0.0  # share of bowed streets that bend twice (an S)


@dataclass(eq=False)
class Edge:
    """One street. ``pts`` (M, 2) centre line from node ``a`` to node ``b`` (metres)."""

    a: int
    b: int
    pts: np.ndarray
    lanes: int
    lane_w: float
    parking: tuple[bool, bool]  # (left, right) of the a->b direction
    sidewalk: tuple[float, float]  # width per side (0 = none)
    verge: tuple[float, float]  # width per side (0 = none)
    spur: bool = False
    stub: bool = False  # runs out of the world: drawn, never driven

    @property
    def road_hw(self) -> float:
        """Half width of the driving lanes (class road), metres."""
        return 0.5 * self.lanes * self.lane_w

    @property
    def length(self) -> float:
        d = np.diff(self.pts, axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())


@dataclass
class RoadNetwork:
    nodes: np.ndarray  # (N, 2)
    edges: list[Edge]
    bulbs: dict[int, float] = field(default_factory=dict)  # dead-end node -> bulb radius

    def incident(self, node: int) -> list[tuple[int, bool]]:
        """(edge index, leaves the node in the edge's a->b direction) for every edge at node."""
        out = []
        for i, e in enumerate(self.edges):
            if e.a == node:
                out.append((i, True))
            if e.b == node:
                out.append((i, False))
        return out

    def degree(self, node: int) -> int:
        return len(self.incident(node))

    def clearance(self, node: int) -> float:
        """Distance from a node at which lane paths end and the turn curve begins (metres)."""
        inc = self.incident(node)
        if not inc:
            return 0.0
        hw = max(self.edges[i].road_hw + 2.3 * any(self.edges[i].parking) for i, _ in inc)
        if len(inc) <= 2:
            return hw + 3.0
        return hw + 5.0

    def centerline_points(self, step: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Points along every centre line and their edge index (for distance look-ups)."""
        pts, ids = [], []
        for i, e in enumerate(self.edges):
            p = resample(e.pts, step)
            pts.append(p)
            ids.append(np.full(len(p), i))
        return np.concatenate(pts), np.concatenate(ids)


def resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Polyline (M, 2) -> points every ``step`` metres along it (ends included)."""
    pts = np.asarray(pts, np.float64)
    d = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(d)])
    if s[-1] <= 0:
        return pts[:1].copy()
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])


def _bezier(p0, p1, p2, p3, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def _bowed(a: np.ndarray, b: np.ndarray, bow: float) -> np.ndarray:
    """Centre line from a to b bowed sideways by ``bow`` metres at its middle."""
    d = b - a
    length = float(np.hypot(*d))
    n = max(int(length / 1.0), 2)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    nrm = np.array([-d[1], d[0]]) / max(length, 1e-9)
    return a + t * d + (4 * t * (1 - t)) * bow * nrm


def _segments_cross(p: np.ndarray, q: np.ndarray, tol: float) -> bool:
    """Do two polylines come closer than ``tol`` anywhere (ignoring shared end points)?"""
    tree = cKDTree(resample(q, 1.0))
    d, _ = tree.query(resample(p, 1.0))
    return bool(np.any(d < tol))


def generate_network(style: StreetStyle, rng: np.random.Generator, size_m: float) -> RoadNetwork:
    """The street network of ``style.layout`` inside ``size_m`` less the margin: links dropped
    (keeping the network connected), some bowed, plus cul-de-sac spurs and streets that leave
    the world."""
    if style.layout == "organic":
        return _organic_network(style, rng, size_m)
    if style.layout != "grid":
        raise ValueError(f"unknown street layout {style.layout!r}; known: grid, organic")
    lo, hi = style.margin_m, size_m - style.margin_m
    span = hi - lo
    bx = rng.uniform(*style.block_m)
    by = rng.uniform(*style.block_m) * rng.uniform(0.6, 1.0)
    theta = rng.uniform(-0.3, 0.3)
    c, s = np.cos(theta), np.sin(theta)
    centre = np.array([size_m / 2, size_m / 2])
    reach = span * 0.75
    gi = np.arange(-np.ceil(reach / bx), np.ceil(reach / bx) + 1)
    gj = np.arange(-np.ceil(reach / by), np.ceil(reach / by) + 1)
    phase = rng.uniform(0, 1, 2) * (bx, by)
    grid: dict[tuple[int, int], int] = {}
    outside: dict[tuple[int, int], np.ndarray] = {}
    nodes: list[np.ndarray] = []
    for i in gi:
        for j in gj:
            local = np.array([i * bx + phase[0], j * by + phase[1]])
            local += rng.uniform(-style.jitter_m, style.jitter_m, 2)
            p = centre + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
            if lo <= p[0] <= hi and lo <= p[1] <= hi:
                grid[(int(i), int(j))] = len(nodes)
                nodes.append(p)
            else:
                outside[(int(i), int(j))] = p
    node_arr = np.array(nodes)
    links = []
    for (i, j), k in grid.items():
        for di, dj in ((1, 0), (0, 1)):
            m = grid.get((i + di, j + dj))
            if m is not None:
                links.append((k, m))
    # Drop links at random while the network stays connected and no node is left alone; links
    # along the border stay, so border streets (and the streets leaving the world) don't end.
    border = set()
    for (i, j), k in grid.items():
        if any((i + di, j + dj) in outside for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))):
            border.add(k)
    order = [
        li
        for li in rng.permutation(len(links))
        if not (links[li][0] in border and links[li][1] in border)
    ]
    alive = np.ones(len(links), bool)
    n_drop = int(style.drop_prob * len(links))
    dropped = 0
    for li in order:
        if dropped >= n_drop:
            break
        alive[li] = False
        if not _connected(len(node_arr), [links[k] for k in np.flatnonzero(alive)]):
            alive[li] = True
            continue
        dropped += 1
    links = [links[k] for k in np.flatnonzero(alive)]
    # Remove nodes that now have no link (isolated corners), re-index.
    used = sorted({k for lk in links for k in lk})
    remap = {k: n for n, k in enumerate(used)}
    node_arr = node_arr[used]
    links = [(remap[a], remap[b]) for a, b in links]

    edges: list[Edge] = []
    for a, b in links:
        pa, pb = node_arr[a], node_arr[b]
        bow = 0.0
        if rng.random() < style.curve_prob:
            bow = rng.uniform(-1, 1) * style.curve_frac * float(np.hypot(*(pb - pa)))
        pts = _bowed(pa, pb, bow)
        if bow and any(_segments_cross(pts[3:-3], e.pts, 12.0) for e in edges):
            pts = _bowed(pa, pb, 0.0)
        edges.append(_street(a, b, pts, style, rng))
    net = RoadNetwork(node_arr, edges)
    _add_culdesacs(net, style, rng, lo, hi)
    # Streets that leave the world from the border nodes, so the town goes on past its edge.
    inv = {v: k for k, v in remap.items()}
    old_key = {n: key for key, n in grid.items()}
    for new_i in range(len(node_arr)):
        i, j = old_key[inv[new_i]]
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            q = outside.get((i + di, j + dj))
            if q is None or rng.random() < style.drop_prob:
                continue
            p = node_arr[new_i]
            d = (q - p) / max(np.hypot(*(q - p)), 1e-9)
            far = p + d * (2 * size_m)
            # Clip at 10 m past the world's edge.
            t_exit = min(
                ((0 - 10 - p[k]) / d[k] if d[k] < 0 else (size_m + 10 - p[k]) / d[k])
                for k in (0, 1) if abs(d[k]) > 1e-9
            )
            far = p + d * t_exit
            net.nodes = np.vstack([net.nodes, far[None]])
            e = _street(new_i, len(net.nodes) - 1, _bowed(p, far, 0.0), style, rng)
            e.stub = True
            net.edges.append(e)
    _add_bulbs(net, style, rng, len(node_arr))
    return net


def _add_bulbs(net: RoadNetwork, style: StreetStyle, rng: np.random.Generator, n_inner: int) -> None:
    """Every drivable dead end among the first ``n_inner`` nodes gets a turning bulb."""
    for k in range(n_inner):
        drivable = [i for i, _ in net.incident(k) if not net.edges[i].stub]
        if len(drivable) == 1 and k not in net.bulbs:
            net.bulbs[k] = float(rng.uniform(*style.bulb_radius_m))
    for k in list(net.bulbs):
        if k >= n_inner and net.degree(k) != 1:
            del net.bulbs[k]


def _poisson_disk(rng: np.random.Generator, lo: float, hi: float, spacing: float,
                  tries: int = 4000) -> np.ndarray:  # fmt: skip
    """Points (N, 2) in [lo, hi]^2 at least ``spacing`` metres apart (dart throwing)."""
    pts: list[np.ndarray] = []
    for _ in range(tries):
        p = rng.uniform(lo, hi, 2)
        if all(float(np.hypot(*(p - q))) >= spacing for q in pts):
            pts.append(p)
    return np.array(pts)


def _bend(a: np.ndarray, b: np.ndarray, style: StreetStyle, rng: np.random.Generator) -> np.ndarray:
    """Centre line a -> b: straight, bowed once, or (``s_curve_prob``) bent into an S."""
    if rng.random() >= style.curve_prob:
        return _bowed(a, b, 0.0)
    length = float(np.hypot(*(b - a)))
    bow = rng.uniform(-1, 1) * style.curve_frac * length
    if rng.random() >= style.s_curve_prob:
        return _bowed(a, b, bow)
    mid = 0.5 * (a + b)
    return np.concatenate([_bowed(a, mid, bow * 0.5), _bowed(mid, b, -bow * 0.5)[1:]])


def _organic_network(style: StreetStyle, rng: np.random.Generator, size_m: float) -> RoadNetwork:
    """Junctions from a Poisson-disk sample, linked by the Delaunay triangulation less its
    long links and the links that meet another at less than ``style.min_junction_deg``, then
    thinned like the grid (``drop_prob``, connected). The outer ring stays, and some of its
    junctions send a street out of the world."""
    from scipy.spatial import ConvexHull, Delaunay

    lo, hi = style.margin_m, size_m - style.margin_m
    spacing = float(rng.uniform(*style.block_m)) * 0.8
    nodes = _poisson_disk(rng, lo, hi, spacing)
    while len(nodes) < 4:  # a small world: closer junctions rather than no network
        spacing *= 0.8
        if spacing < 20.0:
            raise ValueError(f"world too small for organic streets ({hi - lo:.0f} m inside the margin)")
        nodes = _poisson_disk(rng, lo, hi, spacing)
    tri = Delaunay(nodes)
    links_set: set[tuple[int, int]] = set()
    for simplex in tri.simplices:
        for i in range(3):
            a, b = int(simplex[i]), int(simplex[(i + 1) % 3])
            links_set.add((min(a, b), max(a, b)))
    ring = {int(k) for k in ConvexHull(nodes).vertices}
    length = {lk: float(np.hypot(*(nodes[lk[0]] - nodes[lk[1]]))) for lk in links_set}
    links = sorted(links_set, key=lambda lk: -length[lk])
    alive = dict.fromkeys(links, True)

    def live() -> list[tuple[int, int]]:
        return [lk for lk in links if alive[lk]]

    def try_drop(lk: tuple[int, int]) -> bool:
        alive[lk] = False
        if not _connected(len(nodes), live()):
            alive[lk] = True
            return False
        return True

    for lk in links:  # longest first: long links span blocks that should be filled
        if length[lk] > 1.9 * spacing:
            try_drop(lk)
    min_ang = np.deg2rad(style.min_junction_deg)
    for _ in range(3):
        for k in range(len(nodes)):
            inc = [lk for lk in live() if k in lk]
            if len(inc) < 2:
                continue
            ang = {lk: float(np.arctan2(*(nodes[lk[0] + lk[1] - k] - nodes[k])[::-1])) for lk in inc}
            order = sorted(inc, key=lambda lk: ang[lk])
            for x, y in zip(order, order[1:] + order[:1], strict=True):
                gap = (ang[y] - ang[x]) % (2 * np.pi)
                if gap < min_ang and alive[x] and alive[y]:
                    try_drop(x if length[x] >= length[y] else y)
    n_drop = int(style.drop_prob * len(live()))
    dropped = 0
    for li in rng.permutation(len(links)):
        lk = links[int(li)]
        if dropped >= n_drop:
            break
        if not alive[lk] or (lk[0] in ring and lk[1] in ring):
            continue
        dropped += try_drop(lk)
    final = live()
    used = sorted({k for lk in final for k in lk})
    remap = {k: n for n, k in enumerate(used)}
    node_arr = nodes[used]
    edges: list[Edge] = []
    for a0, b0 in final:
        a, b = remap[a0], remap[b0]
        pts = _bend(node_arr[a], node_arr[b], style, rng)
        if any(_segments_cross(pts[3:-3], e.pts, 12.0) for e in edges):
            pts = _bowed(node_arr[a], node_arr[b], 0.0)
        edges.append(_street(a, b, pts, style, rng))
    net = RoadNetwork(node_arr, edges)
    _add_culdesacs(net, style, rng, lo, hi)
    n_inner = len(net.nodes)
    centre = np.array([size_m / 2, size_m / 2])
    for k0 in sorted(ring & set(used)):
        if rng.random() < style.drop_prob:
            continue
        k = remap[k0]
        p = net.nodes[k]
        out = p - centre
        phi = float(np.arctan2(out[1], out[0])) + rng.uniform(-0.4, 0.4)
        d = np.array([np.cos(phi), np.sin(phi)])
        t_exit = min(
            ((0 - 10 - p[j]) / d[j] if d[j] < 0 else (size_m + 10 - p[j]) / d[j])
            for j in (0, 1) if abs(d[j]) > 1e-9
        )
        far = p + d * t_exit
        stub_pts = _bowed(p, far, 0.0)
        if any(_segments_cross(stub_pts[15:], e.pts, 15.0) for e in net.edges):
            continue
        net.nodes = np.vstack([net.nodes, far[None]])
        e = _street(k, len(net.nodes) - 1, stub_pts, style, rng)
        e.stub = True
        net.edges.append(e)
    _add_bulbs(net, style, rng, n_inner)
    return net


def _street(a: int, b: int, pts: np.ndarray, style: StreetStyle, rng: np.random.Generator,
            spur: bool = False) -> Edge:  # fmt: skip
    lanes = 4 if (not spur and rng.random() < style.four_lane_prob) else 2
    lane_w = float(rng.uniform(*style.lane_width_m))
    park = rng.random() < style.parking_prob
    parking = (bool(park and rng.random() < 0.8), bool(park))
    has_sw = rng.random() < style.sidewalk_prob
    sw = float(rng.uniform(*style.sidewalk_width_m)) if has_sw else 0.0
    sidewalk = (sw, sw) if (not has_sw or rng.random() < 0.85) else (sw, 0.0)
    vg = float(rng.uniform(*style.verge_width_m)) if rng.random() < style.verge_prob else 0.0
    return Edge(a, b, pts, lanes, lane_w, parking, sidewalk, (vg, vg), spur)


def _connected(n: int, links: list[tuple[int, int]]) -> bool:
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    used: set[int] = set()
    for a, b in links:
        parent[find(a)] = find(b)
        used.update((a, b))
    if not used:
        return False
    roots = {find(k) for k in used}
    return len(roots) == 1 and len(used) == n


def _add_culdesacs(net: RoadNetwork, style: StreetStyle, rng: np.random.Generator, lo: float,
                   hi: float) -> None:  # fmt: skip
    """Short dead-end spurs off the middle of some streets, into the block beside them."""
    base_edges = list(net.edges)
    for e in base_edges:
        if e.stub or e.length < 70 or rng.random() >= style.culdesac_prob:
            continue
        t = rng.uniform(0.35, 0.65)
        pts = resample(e.pts, 1.0)
        k = int(t * (len(pts) - 1))
        p = pts[k]
        d = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
        d /= max(np.hypot(*d), 1e-9)
        side = 1.0 if rng.random() < 0.5 else -1.0
        ang = rng.uniform(-0.35, 0.35)
        n0 = side * np.array([-d[1], d[0]])
        ca, sa = np.cos(ang), np.sin(ang)
        nd = np.array([ca * n0[0] - sa * n0[1], sa * n0[0] + ca * n0[1]])
        length = rng.uniform(*style.culdesac_len_m)
        bulb = float(rng.uniform(*style.bulb_radius_m))
        end = p + nd * length
        if not (lo + bulb <= end[0] <= hi - bulb and lo + bulb <= end[1] <= hi - bulb):
            continue
        spur_pts = _bowed(p, end, rng.uniform(-0.1, 0.1) * length)
        # Keep well away from every other street (the bulb and both sidewalks must fit).
        body = resample(spur_pts, 1.0)[int(e.road_hw + 12):]
        if len(body) < 5:
            continue
        cl, _ = net.centerline_points(1.0)
        dist, _ = cKDTree(cl).query(body)
        if np.any(dist < 22.0) or cKDTree(cl).query(end)[0] < bulb + 22.0:
            continue
        # Split the host edge at p so the spur starts at a real (T) node.
        ia = len(net.nodes)
        ib = ia + 1
        net.nodes = np.vstack([net.nodes, p[None], end[None]])
        host_idx = net.edges.index(e)
        first, second = pts[: k + 1], pts[k:]
        e1 = Edge(e.a, ia, first, e.lanes, e.lane_w, e.parking, e.sidewalk, e.verge, e.spur)
        e2 = Edge(ia, e.b, second, e.lanes, e.lane_w, e.parking, e.sidewalk, e.verge, e.spur)
        net.edges[host_idx] = e1
        net.edges.append(e2)
        net.edges.append(_street(ia, ib, spur_pts, style, rng, spur=True))
        net.bulbs[ib] = bulb


# ---------------------------------------------------------------------------------------------
# Driving


def _lane(net: RoadNetwork, ei: int, forward: bool) -> np.ndarray:
    """Right-hand lane centre of edge ``ei`` travelled a->b (forward) or b->a, dense (0.5 m)."""
    e = net.edges[ei]
    p = resample(e.pts if forward else e.pts[::-1], 0.5)
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    right = np.column_stack([d[:, 1], -d[:, 0]])
    return p + right * (0.5 * e.lane_w + (0.1 if e.lanes >= 4 else 0.0))


def _trim(p: np.ndarray, start: float, end: float) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    keep = (s >= start) & (s <= s[-1] - end)
    out = p[keep]
    return out if len(out) >= 2 else p[len(p) // 2 : len(p) // 2 + 2]


def _tangent(p: np.ndarray, at_end: bool) -> np.ndarray:
    d = (p[-1] - p[-3]) if at_end else (p[2] - p[0])
    return d / max(np.hypot(*d), 1e-9)


def _dir_near(p: np.ndarray, at_end: bool, span: float = 6.0) -> np.ndarray:
    """Unit direction of a dense (0.5 m) lane over its last (or first) ``span`` metres."""
    k = min(int(span / 0.5), len(p) - 1)
    d = (p[-1] - p[-1 - k]) if at_end else (p[k] - p[0])
    return d / max(np.hypot(*d), 1e-9)


def _uturn(net: RoadNetwork, ei: int, forward: bool, node: int) -> tuple[np.ndarray, float]:
    """Path around the bulb at dead-end ``node`` (counter-clockwise, as right-hand traffic
    does); returns (points, how much of the lane before the node it replaces)."""
    e = net.edges[ei]
    rb = net.bulbs[node]
    o = 0.5 * e.lane_w
    r = max(rb - 2.8, o + 1.0)
    lane = _lane(net, ei, forward)
    d = _dir_near(lane, at_end=True, span=8.0)
    left = np.array([-d[1], d[0]])
    c = net.nodes[node]

    def at(u: float, v: float) -> np.ndarray:
        return c + d * u + left * v

    ls = rb - 0.5
    th0 = np.deg2rad(-55.0)
    a, b = at(-ls, -o), at(-ls, o)
    p = at(r * np.cos(th0), r * np.sin(th0))
    q = at(r * np.cos(-th0), r * np.sin(-th0))
    tp = d * -np.sin(th0) + left * np.cos(th0)  # circle tangent (CCW) at p
    tq = d * -np.sin(-th0) + left * np.cos(-th0)
    k = 0.4 * float(np.hypot(*(p - a)))
    s_in = _bezier(a, a + d * k, p - tp * k, p, 40)
    ang = np.linspace(th0, -th0, 50)
    arc = c + np.outer(r * np.cos(ang), d) + np.outer(r * np.sin(ang), left)
    s_out = _bezier(q, q + tq * k, b + d * k, b, 40)
    return np.concatenate([s_in, arc[1:-1], s_out]), ls


def _turn(net: RoadNetwork, node: int, lane_in: np.ndarray, lane_out: np.ndarray, e_in: Edge,
          e_out: Edge, corner_r: float) -> tuple[float, float, np.ndarray]:  # fmt: skip
    """The curve from one lane into the next at ``node``: a near-circular arc tangent to both
    lane lines, its radius set by the curb fillet for right turns (so the car follows the
    corner) and roomy for left turns. Returns (lane length to cut before the node, lane length
    to skip after it, arc points)."""
    d_in, d_out = _dir_near(lane_in, at_end=True), _dir_near(lane_out, at_end=False)
    a, b = lane_in[-1], lane_out[0]
    cross = float(d_in[0] * d_out[1] - d_in[1] * d_out[0])
    theta = float(np.arccos(np.clip(np.dot(d_in, d_out), -1.0, 1.0)))
    lim_in, lim_out = 0.45 * e_in.length, 0.45 * e_out.length
    if theta < 0.15:  # straight on
        c_in, c_out = min(3.0, lim_in), min(3.0, lim_out)
        p0 = a - d_in * c_in
        p3 = b + d_out * c_out
        k = 0.35 * float(np.hypot(*(p3 - p0)))
        return c_in, c_out, _bezier(p0, p0 + d_in * k, p3 - d_out * k, p3, 20)[1:-1]
    # Where the two lane lines cross: a + d_in t = b + d_out u.
    m = np.column_stack([d_in, -d_out])
    t_x, u_x = np.linalg.solve(m, b - a)
    o_in, o_out = 0.5 * e_in.lane_w, 0.5 * e_out.lane_w
    if cross < 0:  # right turn: hug the curb fillet
        radius = corner_r + min(e_in.road_hw - o_in, e_out.road_hw - o_out) - 0.2
        radius = max(radius, 4.5)
    else:
        radius = max(corner_r + 4.0, 8.0)
    tl = radius * np.tan(min(theta, 2.6) / 2)
    c_in = float(np.clip(tl - t_x, 1.0, lim_in))
    c_out = float(np.clip(tl + u_x, 1.0, lim_out))
    p0 = a - d_in * c_in
    p3 = b + d_out * c_out
    k = (4.0 / 3.0) * np.tan(min(theta, 2.6) / 4) * radius
    k = float(min(k, 0.6 * np.hypot(*(p3 - p0))))
    return c_in, c_out, _bezier(p0, p0 + d_in * k, p3 - d_out * k, p3, 40)[1:-1]


def plan_route(net: RoadNetwork, rng: np.random.Generator, length_m: float,
               corner_r: float = 6.0) -> np.ndarray:  # fmt: skip
    """A smooth drive (dense polyline, ~0.25 m spacing, metres) of at least ``length_m``
    through the network: right-hand lanes, arcs at junctions, U-turns in bulbs.
    ``corner_r`` is the curb fillet radius at junctions (metres)."""
    cand = [i for i, e in enumerate(net.edges) if e.length > 30 and not e.stub]
    ei = int(rng.choice(cand if cand else np.arange(len(net.edges))))
    forward = bool(rng.random() < 0.5)
    pieces: list[np.ndarray] = []
    total = 0.0
    start_cut = float(rng.uniform(0.2, 0.6) * net.edges[ei].length)
    recent: list[int] = []
    while total < length_m + 20.0:
        e = net.edges[ei]
        n_to = e.b if forward else e.a
        lane = _lane(net, ei, forward)
        if n_to in net.bulbs:
            turn, ls = _uturn(net, ei, forward, n_to)
            seg = _trim(lane, start_cut, ls)  # the lane ends where the U-turn starts
            pieces.append(seg)
            pieces.append(turn)
            nxt, nfwd = ei, not forward
            start_cut = ls
        else:
            options = [(i, f) for i, f in net.incident(n_to) if i != ei and not net.edges[i].stub]
            if not options:
                options = [(ei, not forward)]
            tin = _dir_near(lane, at_end=True)
            weights = []
            for i, f in options:
                tout = _dir_near(_lane(net, i, f), at_end=False)
                w = 1.0 + 1.5 * max(float(np.dot(tin, tout)), 0.0)
                if i in recent:
                    w *= 0.2
                if net.edges[i].b in net.bulbs or net.edges[i].a in net.bulbs:
                    w *= 0.6
                weights.append(w)
            wts = np.array(weights)
            nxt, nfwd = options[int(rng.choice(len(options), p=wts / wts.sum()))]
            nxt_full = _lane(net, nxt, nfwd)
            c_in, c_out, arc = _turn(net, n_to, lane, nxt_full, e, net.edges[nxt], corner_r)
            seg = _trim(lane, start_cut, c_in)
            pieces.append(seg)
            start_cut = c_out
            pieces.append(arc)
        total += sum(float(np.hypot(*np.diff(pp, axis=0).T).sum()) for pp in pieces[-2:])
        recent = (recent + [ei])[-6:]
        ei, forward = nxt, nfwd
    path = np.concatenate(pieces)
    # Drop repeated points, resample evenly and smooth: kinks where pieces meet disappear.
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > 1e-6])
    path = resample(path[keep], 0.25)
    path = np.column_stack([gaussian_filter1d(path[:, i], 3.0, mode="nearest") for i in (0, 1)])
    return path
