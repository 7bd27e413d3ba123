"""A tiny hand-made world for the sensor and writer tests (raw arrays, no world generator).

A straight road along world x (road |y| < 4 m, sidewalk to 6 m, terrain beyond), a row of
building boxes on each side and a few parked cars with instance ids. Road surface at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.grid import GridSpec
from perception.labels import raw_to_train


@dataclass(frozen=True)
class ToyMesh:
    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_instance: np.ndarray
    tri_albedo: np.ndarray


_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], dtype=np.int32,
)  # fmt: skip


def box_vertices(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float32,
    )  # fmt: skip


def quad_vertices(x0: float, x1: float, y0: float, y1: float, z: float = 0.0) -> np.ndarray:
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float32)


_QUAD_FACES = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


@dataclass(frozen=True)
class Part:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    raw: int
    instance: int = 0
    albedo: tuple[float, float, float] = (0.5, 0.5, 0.5)


def toy_parts(length: float = 240.0) -> list[Part]:
    x0, x1 = -length / 2, length / 2
    parts = [
        Part((x0, -4.0, 0.0), (x1, 4.0, 0.0), 40, albedo=(0.12, 0.12, 0.13)),
        Part((x0, 4.0, 0.0), (x1, 6.0, 0.0), 48, albedo=(0.45, 0.45, 0.42)),
        Part((x0, -6.0, 0.0), (x1, -4.0, 0.0), 48, albedo=(0.45, 0.45, 0.42)),
        Part((x0, 6.0, 0.0), (x1, 60.0, 0.0), 72, albedo=(0.30, 0.42, 0.18)),
        Part((x0, -60.0, 0.0), (x1, -6.0, 0.0), 72, albedo=(0.30, 0.42, 0.18)),
    ]
    for k, x in enumerate(np.arange(x0 + 5, x1 - 15, 20.0)):
        side = 1 if k % 2 == 0 else -1
        y_near = 10.0 * side
        y_far = 20.0 * side
        parts.append(Part((x, min(y_near, y_far), 0.0), (x + 12, max(y_near, y_far), 8.0), 50,
                          albedo=(0.6, 0.5, 0.4)))  # fmt: skip
    for k, x in enumerate(np.arange(x0 + 12, x1 - 10, 25.0)):
        parts.append(Part((x, -3.6, 0.0), (x + 4.2, -1.8, 1.5), 10, instance=k + 1,
                          albedo=(0.7, 0.1, 0.1)))  # fmt: skip
    return parts


def toy_mesh(parts: list[Part]) -> ToyMesh:
    verts, faces, cls, inst, alb = [], [], [], [], []
    nv = 0
    for p in parts:
        flat = p.lo[2] == p.hi[2]
        v = (
            quad_vertices(p.lo[0], p.hi[0], p.lo[1], p.hi[1], p.lo[2])
            if flat
            else box_vertices(p.lo, p.hi)
        )
        f = _QUAD_FACES if flat else _BOX_FACES
        verts.append(v)
        faces.append(f + nv)
        nv += len(v)
        cls.append(np.full(len(f), p.raw, np.uint16))
        inst.append(np.full(len(f), p.instance, np.uint16))
        alb.append(np.tile(np.asarray(p.albedo, np.float32), (len(f), 1)))
    return ToyMesh(
        np.concatenate(verts), np.concatenate(faces), np.concatenate(cls),
        np.concatenate(inst), np.concatenate(alb),
    )  # fmt: skip


class ToyWorld:
    """World-like object: ``mesh``, ``drive`` (straight along +x), ``truth_bev``."""

    def __init__(self, length: float = 240.0) -> None:
        self.parts = toy_parts(length)
        self.mesh = toy_mesh(self.parts)
        self.length = length

    def drive(
        self, n_frames: int, rng: np.random.Generator, speed_mps: float = 8.0, dt: float = 0.1
    ) -> np.ndarray:
        y = float(rng.uniform(-1.5, -0.5))  # right-hand lane, a random offset per drive
        poses = np.tile(np.eye(4), (n_frames, 1, 1))
        poses[:, 0, 3] = -self.length / 2 + 20 + speed_mps * dt * np.arange(n_frames)
        poses[:, 1, 3] = y
        poses[:, 2, 3] = 1.73
        return poses

    def truth_bev(self, velo_pose: np.ndarray, grid: GridSpec) -> np.ndarray:
        rows, cols = np.indices(grid.shape)
        x, y = grid.cell_to_xy(rows.ravel(), cols.ravel())
        pw = np.stack([x, y, np.zeros_like(x), np.ones_like(x)], 1) @ np.asarray(velo_pose).T
        raw = np.zeros(len(x), np.uint16)
        for p in self.parts:  # later parts (objects) paint over the ground
            inside = (
                (pw[:, 0] >= p.lo[0])
                & (pw[:, 0] < p.hi[0])
                & (pw[:, 1] >= p.lo[1])
                & (pw[:, 1] < p.hi[1])
            )
            raw[inside] = p.raw
        return raw_to_train(raw).reshape(grid.shape)


def flat_world(size: float = 400.0, raw: int = 40, albedo: float = 0.8) -> ToyMesh:
    """Only an infinite-looking ground plane at z = 0 (bright, so every beam returns)."""
    return toy_mesh(
        [Part((-size / 2, -size / 2, 0.0), (size / 2, size / 2, 0.0), raw, albedo=(albedo,) * 3)]
    )
