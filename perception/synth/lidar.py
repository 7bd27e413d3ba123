"""An HDL-64E-like spinning lidar, simulated by ray casting a semantic triangle mesh.

Facts behind the defaults: the HDL-64E's published specification (64 beams
over +2.0 to -24.8 deg, ~2048 firings per turn at 10 Hz, 1.73 m mount, ~2 cm range noise,
~120 m range on bright targets and ~50 m on dark pavement, no return -> no point, the ego car
body blocks returns closer than ~2.5 m).

One scan is cast from one pose (KITTI scans are ego-motion compensated). Every ray of a turn
is cast in a single ``RaycastingScene.cast_rays`` call. Points come out ring-major: beam 0
(the highest) first, each ring in firing order (azimuth from +180 deg clockwise, seen from
above, as the Velodyne spins).

Physics, kept deliberately simple (documented in docs/DATA.md):

* reflectivity rho of a hit = per-class near-infrared reflectivity x (0.5 + triangle albedo
  brightness), clipped to [0.02, 1];
* a return needs ``range <= max_range * sqrt(rho / ref_reflectivity)`` (the lidar equation's
  1/r^2 fall-off; rho = 0.1 gives ~54 m, rho >= ref gives ``max_range``);
* dropout probability ``dropout + grazing_dropout * (1 - |cos(incidence)|) ** grazing_power``;
* remission ``rho * (0.3 + 0.7 |cos(incidence)|)`` with 5 % multiplicative noise, in [0, 1];
* surface roughness: a hit on a rough class (grass, bushes; ``ROUGHNESS_M``) lies a random
  height h ~ N(0, sigma) off the flat mesh, i.e. h / |cos(incidence)| further along the ray
  (clipped to ``max_roughness_shift_m``), so grazing rings on grass smear as in real scans;
* range noise N(0, range_noise_m); returns nearer than ``min_range_m`` are dropped;
* porous vegetation (``porous_vegetation_m`` > 0; off by default, so every preset's data is
  unchanged): a beam that meets foliage (raw class 70) returns from a leaf inside the crown,
  an exponential depth of that mean past the surface it entered, but never past the crown's
  far side (the next surface along the ray) nor ``max_porous_m``. Real crowns and hedges are
  hit throughout their volume; a solid mesh is hit on its near face only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np
import open3d as o3d

from perception.synth.coplanar import CoplanarTies

__all__ = [
    "LidarConfig",
    "LidarScan",
    "MeshLike",
    "MeshScene",
    "beam_elevations_deg",
    "ray_directions",
    "simulate_scan",
    "NIR_REFLECTIVITY",
    "transform_points",
    "ROUGHNESS_M",
]


class MeshLike(Protocol):
    """What the sensors need from a mesh (``perception.synth.mesh.SemanticMesh`` has it).
    Read-only members, so a frozen dataclass satisfies it."""

    @property
    def vertices(self) -> np.ndarray: ...  # (V, 3) float32, world metres
    @property
    def triangles(self) -> np.ndarray: ...  # (T, 3) int32
    @property
    def tri_class(self) -> np.ndarray: ...  # (T,) uint16 raw SemanticKITTI ids
    @property
    def tri_instance(self) -> np.ndarray: ...  # (T,) uint16
    @property
    def tri_albedo(self) -> np.ndarray: ...  # (T, 3) float32 RGB in [0, 1]


@dataclass(frozen=True)
class LidarConfig:
    """Sensor model of the simulated HDL-64E (angles in degrees, lengths in metres)."""

    n_beams: int = 64
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    # "two_block": upper 32 beams +2 .. -8.33 at 1/3 deg, lower 32 -8.83 .. -24.33 at 1/2 deg
    # (the commonly quoted HDL-64E table); "even": n_beams evenly from fov_up to fov_down.
    beam_layout: str = "two_block"
    beam_offset_deg: float = 0.05  # per-beam fixed elevation error, uniform in +-this
    beam_seed: int = 64  # seeds the per-beam offsets: one physical unit for every sequence
    azimuth_steps: int = 2048  # firings per laser per turn (0.176 deg)
    mount_height_m: float = 1.73  # lidar origin above the road (the pose carries it)
    max_range_m: float = 120.0
    ref_reflectivity: float = 0.5  # reflectivity that reaches max_range_m
    min_range_m: float = 2.5  # ego car body
    range_noise_m: float = 0.02
    dropout: float = 0.02
    grazing_dropout: float = 0.25
    grazing_power: float = 8.0
    roughness: bool = True  # per-class surface roughness (ROUGHNESS_M)
    max_roughness_shift_m: float = 1.5
    porous_vegetation_m: float = 0.0  # mean depth of a return inside foliage; 0 = solid crowns
    max_porous_m: float = 3.0

    def __post_init__(self) -> None:
        if self.n_beams < 1 or self.azimuth_steps < 1:
            raise ValueError("LidarConfig: n_beams and azimuth_steps must be >= 1")
        if self.beam_layout not in ("two_block", "even"):
            raise ValueError(
                f"LidarConfig.beam_layout must be two_block|even, got {self.beam_layout!r}"
            )
        if self.beam_layout == "two_block" and self.n_beams != 64:
            raise ValueError("LidarConfig: the two_block layout has exactly 64 beams")
        if not self.fov_down_deg < self.fov_up_deg:
            raise ValueError("LidarConfig: fov_down_deg must be below fov_up_deg")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError("LidarConfig: need 0 <= min_range_m < max_range_m")
        for name in ("dropout", "grazing_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"LidarConfig.{name} must lie in [0, 1]")
        if not (self.porous_vegetation_m >= 0 and self.max_porous_m >= 0):
            raise ValueError("LidarConfig: porous_vegetation_m and max_porous_m must be >= 0")

    @property
    def azimuth_step_deg(self) -> float:
        return 360.0 / self.azimuth_steps


@dataclass(frozen=True)
class LidarScan:
    """One scan: ``points`` (N, 4) float32 x, y, z (m, velodyne frame), remission in [0, 1];
    ``labels`` (N,) uint32 = raw class | instance << 16; ``beam`` (N,) uint8 ring index."""

    points: np.ndarray
    labels: np.ndarray
    beam: np.ndarray


# Near-infrared (905 nm) reflectivity per raw class; unlisted classes use _DEFAULT_NIR.
# Vegetation is bright in NIR although dark green in RGB; retro-reflective signs are brightest.
NIR_REFLECTIVITY: dict[int, float] = {
    10: 0.30, 11: 0.25, 13: 0.30, 15: 0.25, 18: 0.30, 20: 0.30, 30: 0.30,  # vehicles, people
    40: 0.16, 44: 0.18, 48: 0.28, 49: 0.22, 60: 0.60,  # ground; lane marking paint
    50: 0.35, 51: 0.25, 52: 0.30, 70: 0.50, 71: 0.22, 72: 0.32, 80: 0.30, 81: 0.90, 99: 0.30,
}  # fmt: skip
_DEFAULT_NIR = 0.3
POROUS_CLASS = 70  # raw vegetation: crowns, bushes, hedges
# Surface roughness (m, 1 sigma of the height of what a beam hits about the modelled plane):
# the mesh is flat where real grass, bushes and gravel are not.
ROUGHNESS_M: dict[int, float] = {
    40: 0.005,
    44: 0.01,
    48: 0.01,
    49: 0.02,
    60: 0.005,
    70: 0.08,
    72: 0.04,
}
_ROUGH_LUT = np.zeros(1 << 16, dtype=np.float32)
for _raw, _sig in ROUGHNESS_M.items():
    _ROUGH_LUT[_raw] = _sig
_NIR_LUT = np.full(1 << 16, _DEFAULT_NIR, dtype=np.float32)
for _raw, _rho in NIR_REFLECTIVITY.items():
    _NIR_LUT[_raw] = _rho


class MeshScene:
    """A ``RaycastingScene`` over one mesh plus its per-triangle attributes, built once per
    world and shared by the lidar and the cameras. Hits on coplanar triangles that touch are
    settled by ``perception.synth.coplanar`` (Embree's pick among them depends on its BVH)."""

    def __init__(self, mesh: MeshLike, nthreads: int = 0) -> None:
        v = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
        t = np.ascontiguousarray(mesh.triangles, dtype=np.uint32)
        n_tri = len(t)
        for name in ("tri_class", "tri_instance", "tri_albedo"):
            if len(getattr(mesh, name)) != n_tri:
                raise ValueError(
                    f"mesh.{name} has {len(getattr(mesh, name))} rows, expected {n_tri}"
                )
        if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(
                f"mesh needs (V,3) vertices and (T,3) triangles, got {v.shape}, {t.shape}"
            )
        self.scene = o3d.t.geometry.RaycastingScene()
        # The ignores on Tensor(array): Open3D's generated stub gives Tensor(np_array, dtype,
        # device) no defaults, but the binding has them (the array's dtype, CPU:0).
        self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))  # type: ignore[call-overload]
        self.tri_class = np.asarray(mesh.tri_class, dtype=np.uint16)
        self.tri_instance = np.asarray(mesh.tri_instance, dtype=np.uint16)
        self.tri_albedo = np.asarray(mesh.tri_albedo, dtype=np.float32)
        self.nthreads = int(nthreads)
        rows = np.column_stack([self.tri_class, self.tri_instance, self.tri_albedo])
        attr = np.unique(rows, axis=0, return_inverse=True)[1].reshape(-1)  # order-free ids
        self.ties = CoplanarTies.of(v, t, attr)
        bright = self.tri_albedo.mean(axis=1)
        self.tri_roughness = _ROUGH_LUT[self.tri_class]
        self.tri_reflectivity = np.clip(_NIR_LUT[self.tri_class] * (0.5 + bright), 0.02, 1.0)

    def cast(
        self, origins: np.ndarray, dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays (world frame). ``origins`` (N, 3) or (3,), ``dirs`` (N, 3) (any length:
        the hit distance is in units of ``|dir|``) -> (t_hit (N,) float32, inf on a miss;
        triangle id (N,) int64, -1 on a miss; face normal (N, 3) float32)."""
        dirs = np.asarray(dirs, dtype=np.float32)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float32), dirs.shape)
        rays = np.ascontiguousarray(np.concatenate([origins, dirs], axis=1))
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)  # type: ignore[call-overload]
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[prim == np.int64(self.scene.INVALID_ID)] = -1
        prim[~np.isfinite(t_hit)] = -1
        normals = ans["primitive_normals"].numpy()
        self.ties.resolve(origins, dirs, t_hit, prim, normals)
        return t_hit, prim, normals

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, t_far: float = 1e4) -> np.ndarray:
        """Bool (N,): does anything lie on ``origins + t dirs`` for t in (0, t_far)?"""
        dirs = np.asarray(dirs, dtype=np.float32)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float32), dirs.shape)
        rays = np.ascontiguousarray(np.concatenate([origins, dirs], axis=1))
        ans = self.scene.test_occlusions(
            o3d.core.Tensor(rays),  # type: ignore[call-overload]  # stub lacks the defaults
            tnear=0.0,
            tfar=t_far,
            nthreads=self.nthreads,
        )
        return ans.numpy().astype(bool)


@numba.njit(cache=True)
def _transform(p, rot, trans):  # noqa: ANN001, ANN202
    out = np.empty((p.shape[0], 3), dtype=np.float32)
    for i in range(p.shape[0]):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        for r in range(3):
            out[i, r] = rot[r, 0] * x + rot[r, 1] * y + rot[r, 2] * z + trans[r]
    return out


def transform_points(
    points: np.ndarray, rot: np.ndarray, trans: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) -> (N, 3) float32 ``rot @ p + trans``. A compiled loop: numpy's BLAS matmul of
    an (N, 3) by (3, 3) product gains nothing and its threads stall on a busy machine."""
    p = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float32)
    t = np.zeros(3) if trans is None else np.asarray(trans, dtype=np.float64)
    return _transform(p, np.ascontiguousarray(rot, dtype=np.float64), t)


def beam_elevations_deg(cfg: LidarConfig) -> np.ndarray:
    """(n_beams,) float64 elevation of each laser in degrees, beam 0 highest, fixed per unit
    (the per-beam offsets come from ``cfg.beam_seed``), clipped to the configured FOV."""
    if cfg.beam_layout == "two_block":
        upper = 2.0 - np.arange(32) / 3.0  # +2 .. -8.33
        lower = -8.83 - 0.5 * np.arange(32)  # -8.83 .. -24.33
        nominal = np.concatenate([upper, lower])
    else:
        nominal = np.linspace(cfg.fov_up_deg, cfg.fov_down_deg, cfg.n_beams)
    offsets = np.random.default_rng(cfg.beam_seed).uniform(
        -cfg.beam_offset_deg, cfg.beam_offset_deg, cfg.n_beams
    )
    return np.clip(nominal + offsets, cfg.fov_down_deg, cfg.fov_up_deg)


def ray_directions(cfg: LidarConfig) -> np.ndarray:
    """(n_beams * azimuth_steps, 3) float32 unit ray directions in the velodyne frame,
    ring-major (beam 0 first), azimuth from +180 deg decreasing (clockwise from above)."""
    el = np.deg2rad(beam_elevations_deg(cfg))[:, None]
    az = np.pi - 2.0 * np.pi * np.arange(cfg.azimuth_steps) / cfg.azimuth_steps
    az = az[None, :]
    d = np.stack(
        np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
    )
    return d.reshape(-1, 3).astype(np.float32)


def simulate_scan(
    scene: MeshScene,
    velo_pose: np.ndarray,
    cfg: LidarConfig,
    rng: np.random.Generator,
    directions: np.ndarray | None = None,
) -> LidarScan:
    """Cast one full turn from ``velo_pose`` ((4, 4) velodyne -> world) -> ``LidarScan`` in
    the velodyne frame. ``directions`` may pass a cached ``ray_directions(cfg)``."""
    pose = np.asarray(velo_pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"velo_pose must be (4, 4), got {pose.shape}")
    d_sensor = ray_directions(cfg) if directions is None else directions
    n_rays = len(d_sensor)
    d_world = transform_points(d_sensor, pose[:3, :3])
    t_hit, prim, normals = scene.cast(pose[:3, 3], d_world)
    hit = prim >= 0
    idx = np.flatnonzero(hit)
    tri = prim[idx]
    rng_t = t_hit[idx].astype(np.float64)
    cos_inc = np.abs(np.einsum("ij,ij->i", normals[idx], d_world[idx]))
    rho = scene.tri_reflectivity[tri].astype(np.float64)
    # Random draws for every ray, so the stream does not depend on what was hit.
    u_drop = rng.random(n_rays)[idx]
    noise = rng.normal(0.0, 1.0, n_rays)[idx]
    rem_noise = rng.normal(0.0, 1.0, n_rays)[idx]
    bump = rng.normal(0.0, 1.0, n_rays)[idx]
    max_r = np.minimum(cfg.max_range_m, cfg.max_range_m * np.sqrt(rho / cfg.ref_reflectivity))
    p_drop = cfg.dropout + cfg.grazing_dropout * (1.0 - cos_inc) ** cfg.grazing_power
    # Surface roughness: a height offset h ~ N(0, sigma_class) of the hit along the normal
    # moves the return by h / cos(incidence) along the ray (rings on grass smear radially).
    if cfg.roughness:
        h = scene.tri_roughness[tri] * bump
        rough_dr = np.clip(
            h / np.maximum(cos_inc, 0.05), -cfg.max_roughness_shift_m, cfg.max_roughness_shift_m
        )
    else:
        rough_dr = 0.0
    if cfg.porous_vegetation_m > 0:
        # Drawn only when on, so the stream (and every dataset made without it) is unchanged.
        depth = rng.exponential(cfg.porous_vegetation_m, n_rays)[idx]
        leaf = np.flatnonzero(scene.tri_class[tri] == POROUS_CLASS)
        if leaf.size:
            ray = idx[leaf]
            eps = 1e-3
            inside = pose[:3, 3] + d_world[ray] * (t_hit[ray] + eps)[:, None]
            t_far, _, _ = scene.cast(inside, d_world[ray])
            room = np.maximum(np.minimum(t_far.astype(np.float64) - eps, cfg.max_porous_m), 0.0)
            rng_t[leaf] += np.minimum(depth[leaf], room)  # rng_t is this scan's own copy
    r = rng_t + rough_dr + cfg.range_noise_m * noise
    keep = (rng_t <= max_r) & (u_drop >= p_drop) & (r >= cfg.min_range_m)
    idx, tri, r = idx[keep], tri[keep], r[keep]
    xyz = d_sensor[idx].astype(np.float64) * r[:, None]
    remission = np.clip(
        rho[keep] * (0.3 + 0.7 * cos_inc[keep]) * (1.0 + 0.05 * rem_noise[keep]), 0, 1
    )
    points = np.empty((len(idx), 4), dtype=np.float32)
    points[:, :3] = xyz
    points[:, 3] = remission
    labels = scene.tri_class[tri].astype(np.uint32) | (
        scene.tri_instance[tri].astype(np.uint32) << 16
    )
    beam = (idx // cfg.azimuth_steps).astype(np.uint8)
    return LidarScan(points=points, labels=labels, beam=beam)
