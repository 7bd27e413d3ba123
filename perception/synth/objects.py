"""3-D objects of the world (buildings, trees, fences, cars, ...) and their top-down footprints.

A ``Scene`` collects object meshes together with 2-D footprints (world metres) that carry the
object's raw class and its height span; the world's truth raster is painted from these
footprints, so the truth BEV and the meshes describe the same objects. A placement raster
(``occupied``) lets the generator keep solid objects from intersecting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.synth.mesh import SemanticMesh, box, cylinder, ellipsoid, extruded_polygon
from perception.synth.raster import RasterFrame

__all__ = ["Footprint", "Scene", "rect"]


@dataclass(frozen=True)
class Footprint:
    """A top-down shape: ``kind`` 'poly' (xy (N, 2)), 'disc' (xy (1, 2), size = radius) or
    'line' (xy (N, 2) polyline, size = width); raw class; z span (metres above the road)."""

    kind: str
    xy: np.ndarray
    raw: int
    z0: float
    z1: float
    size: float = 0.0
    centre: tuple[float, float, float] | None = None  # 'crown': ellipsoid centre ...
    rz: float = 0.0  # ... and vertical semi-axis

    def clipped(self, ceiling: float) -> np.ndarray:
        """A 'crown' outline (K, 2) of the part of the ellipsoid below ``ceiling``."""
        assert self.centre is not None, "clipped() needs a 'crown' footprint's centre"
        cx, cy, cz = self.centre
        dz = max(cz - ceiling, 0.0)
        f = float(np.sqrt(max(1.0 - (dz / self.rz) ** 2, 0.0)))
        return np.array([cx, cy]) + (self.xy - (cx, cy)) * f


def rect(center: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle (length along ``yaw``), counter-clockwise."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = np.array([c, s]) * length / 2, np.array([-s, c]) * width / 2
    p = np.asarray(center, np.float64)[:2]
    return np.array([p - ex - ey, p + ex - ey, p + ex + ey, p - ex + ey])


def _hull(vertices: np.ndarray) -> np.ndarray:
    """Convex hull (K, 2) of the xy of some vertices (a crown's top-down outline)."""
    import cv2

    h = cv2.convexHull(np.ascontiguousarray(vertices[:, :2], np.float32).reshape(-1, 1, 2))
    return h.reshape(-1, 2).astype(np.float64)


_CAR_COLOURS = np.array(
    [[0.8, 0.8, 0.82], [0.1, 0.1, 0.12], [0.55, 0.56, 0.6], [0.6, 0.08, 0.08], [0.1, 0.2, 0.5],
     [0.9, 0.9, 0.88], [0.3, 0.35, 0.3], [0.7, 0.6, 0.4], [0.2, 0.4, 0.7], [0.45, 0.1, 0.15]],
    np.float32,
)  # fmt: skip


@dataclass
class Scene:
    """Accumulates meshes, footprints and a placement raster for one world."""

    frame: RasterFrame
    rng: np.random.Generator
    meshes: list[SemanticMesh] = field(default_factory=list)
    footprints: list[Footprint] = field(default_factory=list)
    occupied: np.ndarray | None = None
    next_instance: int = 1
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.occupied is None:
            self.occupied = self.frame.zeros(np.uint8)

    @property
    def placement(self) -> np.ndarray:
        """``occupied``, known to be set once ``__post_init__`` has run."""
        assert self.occupied is not None
        return self.occupied

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def _instance(self) -> int:
        i = self.next_instance
        self.next_instance = i + 1 if i < 65535 else 1
        return i

    # -- placement ----------------------------------------------------------------------------
    def is_free(self, poly: np.ndarray, allowed: np.ndarray | None = None,
                allowed_values: tuple[int, ...] = ()) -> bool:  # fmt: skip
        """True when no solid object lies under the polygon (and, with ``allowed``, every
        covered pixel of that raster has one of ``allowed_values``)."""
        m = self._poly_mask(poly)
        if m is None:
            return False
        r0, c0, sub = m
        h, w = sub.shape
        if np.any(self.placement[r0:r0 + h, c0:c0 + w][sub]):
            return False
        if allowed is not None:
            vals = allowed[r0:r0 + h, c0:c0 + w][sub]
            if not np.all(np.isin(vals, allowed_values)):
                return False
        return True

    def _poly_mask(self, poly: np.ndarray) -> tuple[int, int, np.ndarray] | None:
        uv = self.frame.to_px(poly)
        c0 = int(np.floor(uv[:, 0].min())) - 1
        r0 = int(np.floor(uv[:, 1].min())) - 1
        c1 = int(np.ceil(uv[:, 0].max())) + 2
        r1 = int(np.ceil(uv[:, 1].max())) + 2
        n = self.frame.n
        if c0 < 0 or r0 < 0 or c1 > n or r1 > n:
            return None
        import cv2

        sub = np.zeros((r1 - r0, c1 - c0), np.uint8)
        pts = np.round((uv - (c0, r0)) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(sub, [pts], 1, cv2.LINE_8, shift=4)
        return r0, c0, sub.astype(bool)

    def mark(self, poly: np.ndarray) -> None:
        self.frame.fill_polygon(self.placement, poly, 1)

    def mark_disc(self, center: np.ndarray, radius: float) -> None:
        self.frame.fill_disc(self.placement, center, radius, 1)

    def disc_free(self, center: np.ndarray, radius: float) -> bool:
        a = np.linspace(0, 2 * np.pi, 10, endpoint=False)
        return self.is_free(np.asarray(center)[:2] + radius * np.column_stack([np.cos(a), np.sin(a)]))

    # -- objects ------------------------------------------------------------------------------
    def building(self, poly: np.ndarray, height: float, albedo: np.ndarray, base_z: float = 0.0,
                 mark: bool = True) -> None:  # fmt: skip
        roof = albedo * self.rng.uniform(0.5, 0.8)
        self.meshes.append(extruded_polygon(poly, base_z - 0.05, height, 50, 0, albedo, roof,
                                            jitter=0.04, rng=self.rng))  # fmt: skip
        self.footprints.append(Footprint("poly", np.asarray(poly, np.float64), 50, base_z, height))
        if mark:
            self.mark(poly)
        self._count("building")

    def wall(self, a: np.ndarray, b: np.ndarray, height: float, thickness: float, raw: int,
             albedo: np.ndarray, base_z: float) -> None:  # fmt: skip
        """A straight fence / wall / hedge segment from a to b (raw 51 fence or 70 hedge)."""
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        d = b - a
        length = float(np.hypot(*d))
        if length < 0.2:
            return
        yaw = float(np.arctan2(d[1], d[0]))
        mid = 0.5 * (a + b)
        self.meshes.append(box((mid[0], mid[1], base_z + height / 2), (length, thickness, height),
                               yaw, raw, 0, albedo, jitter=0.05, rng=self.rng,
                               bottom=False))  # fmt: skip
        # Footprints of thin things are drawn at least 0.2 m wide so that a 0.2 m BEV never
        # shows gaps in a continuous fence.
        self.footprints.append(Footprint("line", np.stack([a, b]), raw, base_z, base_z + height,
                                         max(thickness, 0.2)))  # fmt: skip
        self.frame.draw_polyline(self.placement, np.stack([a, b]), 1, max(thickness, 0.2))

    def tree(self, xy: np.ndarray, height: float, crown_r: float, base_z: float,
             conifer: bool = False,
             crown_base_m: tuple[float, float] = (1.2, 4.0)) -> None:  # fmt: skip
        """A trunk and an ellipsoid crown whose lowest point lies ``crown_base_m`` (range,
        metres above ``base_z``) up; conifers start lower (0.3-1.5 m)."""
        rng = self.rng
        trunk_r = float(np.clip(0.06 * crown_r + rng.uniform(0.05, 0.12), 0.08, 0.45))
        # Many crowns hang low enough to show below the BEV ceiling; some only their trunk.
        crown_base = rng.uniform(*crown_base_m) if not conifer else rng.uniform(0.3, 1.5)
        crown_base = min(crown_base, 0.5 * height)
        crown_h = height - crown_base
        inst = self._instance()
        trunk_top = crown_base + 0.35 * crown_h
        self.meshes.append(cylinder(tuple(xy), base_z - 0.05, base_z + trunk_top, trunk_r, 71, inst,
                                    rng.uniform(0.25, 0.4) * np.array([1.0, 0.8, 0.6]),
                                    segments=6, top=False))  # fmt: skip
        g = np.array([rng.uniform(0.15, 0.35), rng.uniform(0.35, 0.6), rng.uniform(0.1, 0.25)])
        rz = crown_h / 2
        rxy = crown_r if not conifer else crown_r * 0.8
        crown = ellipsoid((xy[0], xy[1], base_z + crown_base + rz),
                          (rxy, rxy * rng.uniform(0.85, 1.15), rz), 70, inst, g, segments=8,
                          rings=5, roughness=0.12, rng=rng, jitter=0.15)  # fmt: skip
        self.meshes.append(crown)
        self.footprints.append(Footprint("disc", np.asarray(xy, np.float64)[None], 71, base_z,
                                         base_z + trunk_top, max(trunk_r, 0.15)))  # fmt: skip
        cz = base_z + crown_base + rz
        self.footprints.append(Footprint("crown", _hull(crown.vertices), 70,
                                         float(crown.vertices[:, 2].min()), base_z + height,
                                         centre=(float(xy[0]), float(xy[1]), cz), rz=rz))  # fmt: skip
        self.mark_disc(xy, trunk_r + 0.1)
        self._count("tree")

    def bush(self, xy: np.ndarray, radius: float, height: float, base_z: float) -> None:
        rng = self.rng
        g = np.array([rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.5), rng.uniform(0.1, 0.2)])
        m = ellipsoid((xy[0], xy[1], base_z + height * 0.45),
                      (radius, radius * rng.uniform(0.8, 1.2), height * 0.55), 70, 0, g,
                      segments=6, rings=3, roughness=0.15, rng=rng, jitter=0.15)  # fmt: skip
        self.meshes.append(m)
        self.footprints.append(Footprint("crown", _hull(m.vertices), 70, base_z, base_z + height,
                                         centre=(float(xy[0]), float(xy[1]), base_z + height * 0.45),
                                         rz=height * 0.55))  # fmt: skip
        self.mark_disc(xy, radius * 0.8)
        self._count("bush")

    def pole(self, xy: np.ndarray, height: float, base_z: float, sign: bool = False,
             sign_yaw: float = 0.0, lamp_dir: np.ndarray | None = None) -> None:  # fmt: skip
        rng = self.rng
        r = rng.uniform(0.06, 0.12)
        grey = np.full(3, rng.uniform(0.35, 0.6), np.float32)
        self.meshes.append(cylinder(tuple(xy), base_z - 0.05, base_z + height, r, 80, 0, grey,
                                    segments=6))  # fmt: skip
        self.footprints.append(Footprint("disc", np.asarray(xy, np.float64)[None], 80, base_z,
                                         base_z + height, max(r, 0.12)))  # fmt: skip
        if lamp_dir is not None:
            arm = 1.5
            tip = np.asarray(xy) + lamp_dir * arm
            mid = 0.5 * (np.asarray(xy) + tip)
            yaw = float(np.arctan2(lamp_dir[1], lamp_dir[0]))
            self.meshes.append(box((mid[0], mid[1], base_z + height - 0.1), (arm, 0.12, 0.12), yaw,
                                   80, 0, grey))  # fmt: skip
            self.footprints.append(Footprint("line", np.stack([np.asarray(xy), tip]), 80,
                                             base_z + height - 0.2, base_z + height, 0.2))  # fmt: skip
        if sign:
            w = rng.uniform(0.6, 0.9)
            zc = base_z + height - w / 2 - 0.05
            off = np.array([np.cos(sign_yaw), np.sin(sign_yaw)]) * (r + 0.04)
            c = np.asarray(xy) + off
            col = [np.array([0.9, 0.1, 0.1]), np.array([0.1, 0.3, 0.8]), np.array([0.95, 0.85, 0.1]),
                   np.array([0.95, 0.95, 0.95])][int(rng.integers(4))]  # fmt: skip
            self.meshes.append(box((c[0], c[1], zc), (0.04, w, w), sign_yaw, 81, 0, col))
            self.footprints.append(Footprint("poly", rect(c, 0.2, w, sign_yaw), 81, zc - w / 2,
                                             zc + w / 2))  # fmt: skip
        self.mark_disc(xy, r + 0.1)
        self._count("sign" if sign else "pole")

    def vehicle(self, xy: np.ndarray, yaw: float, base_z: float, kind: str = "car") -> bool:
        """Place a parked car or truck if the spot is free; returns whether it was placed."""
        rng = self.rng
        if kind == "truck":
            length, width, height = rng.uniform(6.5, 9.0), rng.uniform(2.3, 2.5), rng.uniform(2.8, 3.5)
            raw = 18
        else:
            length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
            raw = 10
        poly = rect(xy, length, width, yaw)
        if not self.is_free(rect(xy, length + 0.3, width + 0.2, yaw)):
            return False
        inst = self._instance()
        col = _CAR_COLOURS[int(rng.integers(len(_CAR_COLOURS)))] * rng.uniform(0.85, 1.1)
        d = np.array([np.cos(yaw), np.sin(yaw)])
        if kind == "truck":
            cab_l = 1.8
            body_c = np.asarray(xy) - d * cab_l / 2
            cab_c = np.asarray(xy) + d * (length - cab_l) / 2
            self.meshes.append(box((body_c[0], body_c[1], base_z + 0.5 + (height - 0.5) / 2),
                                   (length - cab_l - 0.1, width, height - 0.5), yaw, raw, inst,
                                   np.clip(col + 0.3, 0, 1)))  # fmt: skip
            self.meshes.append(box((cab_c[0], cab_c[1], base_z + 0.3 + 1.2), (cab_l, width, 2.4),
                                   yaw, raw, inst, col))  # fmt: skip
            self.meshes.append(box((xy[0], xy[1], base_z + 0.3), (length, width * 0.9, 0.5), yaw,
                                   raw, inst, np.full(3, 0.08)))  # fmt: skip
        else:
            low = height * 0.55
            self.meshes.append(box((xy[0], xy[1], base_z + 0.15 + low / 2), (length, width, low),
                                   yaw, raw, inst, col))  # fmt: skip
            cabin_c = np.asarray(xy) - d * length * 0.05
            self.meshes.append(box((cabin_c[0], cabin_c[1], base_z + 0.15 + low + (height - low - 0.15) / 2),
                                   (length * 0.55, width * 0.9, height - low - 0.15), yaw, raw,
                                   inst, col * 0.6))  # fmt: skip
        self.footprints.append(Footprint("poly", poly, raw, base_z, base_z + height))
        self.mark(poly)
        self._count(kind)
        return True

    def person(self, xy: np.ndarray, base_z: float) -> bool:
        rng = self.rng
        if not self.disc_free(xy, 0.4):
            return False
        h = rng.uniform(1.55, 1.9)
        inst = self._instance()
        col = rng.uniform(0.1, 0.8, 3)
        self.meshes.append(box((xy[0], xy[1], base_z + h * 0.42), (0.3, 0.45, h * 0.84),
                               rng.uniform(0, np.pi), 30, inst, col))  # fmt: skip
        self.meshes.append(ellipsoid((xy[0], xy[1], base_z + h - 0.12), (0.11, 0.11, 0.13), 30,
                                     inst, np.array([0.8, 0.6, 0.5]), segments=6, rings=3))  # fmt: skip
        self.footprints.append(Footprint("disc", np.asarray(xy, np.float64)[None], 30, base_z,
                                         base_z + h, 0.25))  # fmt: skip
        self.mark_disc(xy, 0.3)
        self._count("person")
        return True

    def bicycle(self, xy: np.ndarray, yaw: float, base_z: float) -> bool:
        poly = rect(xy, 1.8, 0.6, yaw)
        if not self.is_free(poly):
            return False
        inst = self._instance()
        col = self.rng.uniform(0.1, 0.9, 3)
        self.meshes.append(box((xy[0], xy[1], base_z + 0.55), (1.75, 0.08, 0.7), yaw, 11, inst, col))
        self.meshes.append(box((xy[0], xy[1], base_z + 0.95), (0.5, 0.5, 0.06), yaw, 11, inst, col))
        self.footprints.append(Footprint("poly", rect(xy, 1.75, 0.5, yaw), 11, base_z, base_z + 1.0))
        self.mark(poly)
        self._count("bicycle")
        return True
