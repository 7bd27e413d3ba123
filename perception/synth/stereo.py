"""A KITTI-like rectified colour stereo pair (cam2 / cam3), rendered by ray casting.

Geometry: the seq-03 row of the KITTI odometry calibration table, verbatim (fx = fy =
721.5377, cx = 609.5593, cy = 172.854, 1242 x 375; P2[0,3] = 44.85728, P3[0,3] = -339.5242,
so cam2 sits 6.2 cm left of cam0 and the colour baseline is 0.5327 m, KITTI's "0.54 m"). A
perfect synthetic rig: the small P2/P3 [1,3] and [2,3] terms are written as 0. Tr (velodyne
-> cam0) has the ideal axis swap [[0,-1,0],[0,0,-1],[1,0,0]] and translation (0, -0.08, -0.27)
m, i.e. the camera is 0.27 m ahead of and 0.08 m below the lidar (1.65 m above the road).

Rendering (one ray per pixel centre, integer (u, v) = pixel centre as in ``P . X``):
colour = albedo(triangle) x procedural texture x (ambient + Lambert sun term with cast
shadows); rays that miss see a sky gradient. The texture is 3-D value noise of the *world*
hit point, so both views see the same surface pattern and stereo matching has texture to lock
onto. Small Gaussian sensor noise is drawn independently per view. Ground truth for the left
view: disparity ``fx * B / Z`` (float, 0 = no hit) and the raw class of the hit triangle
(0 = sky).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from perception.io.calib import Calib
from perception.synth.lidar import MeshScene, transform_points

__all__ = [
    "StereoConfig",
    "StereoFrame",
    "kitti_calib",
    "camera_centre_cam0",
    "pixel_rays_cam",
    "render_view",
    "render_stereo",
    "value_noise",
    "disparity_to_png16",
]

# Ideal KITTI axis swap: velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd).
_R_VELO_TO_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class StereoConfig:
    """Camera rig and renderer settings (pixels, metres, linear RGB in [0, 1])."""

    width: int = 1242
    height: int = 375
    fx: float = 721.5377
    fy: float = 721.5377
    cx: float = 609.5593
    cy: float = 172.854
    p1_tx: float = -387.5744  # P1[0,3] (grey right camera), seq 03
    p2_tx: float = 44.85728  # P2[0,3], seq 03
    p3_tx: float = -339.5242  # P3[0,3], seq 03
    tr_translation: tuple[float, float, float] = (0.0, -0.08, -0.27)
    sun_dir: tuple[float, float, float] = (0.45, 0.30, 0.84)  # world frame, towards the sun
    ambient: float = 0.35
    sun: float = 0.85
    shadows: bool = True
    texture_octaves: tuple[tuple[float, float], ...] = ((1.3, 0.5), (5.1, 0.3), (23.0, 0.2))
    texture_contrast: float = 0.7  # albedo x (1 - c/2 + c * noise)
    sky_horizon: tuple[float, float, float] = (0.78, 0.84, 0.90)
    sky_zenith: tuple[float, float, float] = (0.30, 0.50, 0.85)
    noise_sigma: float = 1.0  # sensor noise, 8-bit levels
    texture_seed: int = 1234

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1 or self.fx <= 0 or self.fy <= 0:
            raise ValueError("StereoConfig: image size and focal length must be positive")
        if self.p2_tx <= self.p3_tx:
            raise ValueError("StereoConfig: cam3 must lie right of cam2 (p2_tx > p3_tx)")

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    @property
    def baseline_m(self) -> float:
        return (self.p2_tx - self.p3_tx) / self.fx


@dataclass(frozen=True)
class StereoFrame:
    """Left/right RGB (H, W, 3) uint8; left-view disparity (H, W) float32 px (0 = none);
    left-view raw class ids (H, W) uint16 (0 = sky); left-view depth Z (H, W) float32 m
    (inf = sky)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    semantic: np.ndarray
    depth: np.ndarray


def kitti_calib(cfg: StereoConfig = StereoConfig()) -> Calib:
    """The calib.txt content of the rig: P0..P3 (3, 4) and Tr (3, 4), KITTI conventions."""
    k = np.array([[cfg.fx, 0.0, cfg.cx], [0.0, cfg.fy, cfg.cy], [0.0, 0.0, 1.0]])

    def proj(tx: float) -> np.ndarray:
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3] = tx
        return p

    tr = np.zeros((3, 4))
    tr[:, :3] = _R_VELO_TO_CAM
    tr[:, 3] = cfg.tr_translation
    return Calib(P0=proj(0.0), P1=proj(cfg.p1_tx), P2=proj(cfg.p2_tx), P3=proj(cfg.p3_tx), Tr=tr)


def camera_centre_cam0(calib: Calib, cam: int) -> np.ndarray:
    """(3,) centre of camera ``cam`` in the rectified cam0 frame (m), from P = K [I | t]."""
    p = calib.P(cam)
    t = np.linalg.solve(p[:, :3], p[:, 3])
    return -t


def pixel_rays_cam(cfg: StereoConfig) -> np.ndarray:
    """(H*W, 3) float64 ray directions in the camera frame for every pixel centre, row-major,
    scaled so that z = 1 (the hit parameter is then the depth Z)."""
    u, v = np.meshgrid(
        np.arange(cfg.width, dtype=np.float64), np.arange(cfg.height, dtype=np.float64)
    )
    d = np.stack([(u - cfg.cx) / cfg.fx, (v - cfg.cy) / cfg.fy, np.ones_like(u)], axis=-1)
    return d.reshape(-1, 3)


@numba.njit(cache=True)
def _lattice(ix: np.int64, iy: np.int64, iz: np.int64, seed: int) -> float:
    h = np.uint64(ix) * np.uint64(0x9E3779B97F4A7C15)
    h ^= np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= np.uint64(iz) * np.uint64(0x165667B19E3779F9)
    h ^= np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return float(h >> np.uint64(40)) / 16777216.0


@numba.njit(cache=True)
def _value_noise(p: np.ndarray, freq: float, seed: int) -> np.ndarray:
    n = p.shape[0]
    out = np.empty(n, dtype=np.float32)
    for i in range(n):
        x = p[i, 0] * freq
        y = p[i, 1] * freq
        z = p[i, 2] * freq
        x0 = np.floor(x)
        y0 = np.floor(y)
        z0 = np.floor(z)
        fx = x - x0
        fy = y - y0
        fz = z - z0
        # smoothstep weights: continuous gradients, no lattice creases
        fx = fx * fx * (3.0 - 2.0 * fx)
        fy = fy * fy * (3.0 - 2.0 * fy)
        fz = fz * fz * (3.0 - 2.0 * fz)
        ix = np.int64(x0)
        iy = np.int64(y0)
        iz = np.int64(z0)
        acc = 0.0
        for dx in range(2):
            wx = fx if dx else 1.0 - fx
            for dy in range(2):
                wy = fy if dy else 1.0 - fy
                for dz in range(2):
                    wz = fz if dz else 1.0 - fz
                    acc += wx * wy * wz * _lattice(ix + dx, iy + dy, iz + dz, seed)
        out[i] = acc
    return out


def value_noise(points: np.ndarray, freq: float, seed: int = 0) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at world points (N, 3) m, lattice spacing 1/freq m."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"value_noise expects (N, 3) points, got {p.shape}")
    return _value_noise(p, float(freq), int(seed))


_SRGB_LEVELS = 4096
_SRGB_LUT = (np.linspace(0.0, 1.0, _SRGB_LEVELS) ** (1.0 / 2.2) * 255.0).astype(np.float32)


@numba.njit(cache=True)
def _lambert(normals, dirs, sun):  # noqa: ANN001, ANN202
    """Flip face normals (M, 3) towards the viewer and return (normals, max(0, n.sun))."""
    m = normals.shape[0]
    out_n = np.empty((m, 3), dtype=np.float32)
    lam = np.empty(m, dtype=np.float32)
    for i in range(m):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        if nx * dirs[i, 0] + ny * dirs[i, 1] + nz * dirs[i, 2] > 0:
            nx, ny, nz = -nx, -ny, -nz
        out_n[i, 0], out_n[i, 1], out_n[i, 2] = nx, ny, nz
        lam[i] = max(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
    return out_n, lam


@numba.njit(cache=True)
def _shade(out, idx, albedo, tri, tex, lam, ambient, sun_k, contrast):  # noqa: ANN001, ANN202
    """Write linear RGB of hit pixels: albedo x texture x (ambient + sun x lambert)."""
    for m in range(idx.shape[0]):
        t = albedo.dtype.type(1.0 - 0.5 * contrast + contrast * tex[m])
        light = ambient + sun_k * lam[m]
        for c in range(3):
            out[idx[m], c] = albedo[tri[m], c] * t * light


def _to_srgb8(linear: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] -> 8-bit sRGB-like (gamma 2.2) plus additive noise in levels."""
    q = np.clip(linear * (_SRGB_LEVELS - 1) + 0.5, 0, _SRGB_LEVELS - 1).astype(np.intp)
    srgb = _SRGB_LUT[q]
    srgb += noise
    return np.clip(np.rint(srgb), 0, 255).astype(np.uint8)


@lru_cache(maxsize=4)
def _pixel_rays_cached(cfg: StereoConfig) -> np.ndarray:
    rays = pixel_rays_cam(cfg).astype(np.float32)
    rays.setflags(write=False)
    return rays


def render_view(
    scene: MeshScene,
    velo_pose: np.ndarray,
    calib: Calib,
    cam: int,
    cfg: StereoConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render camera ``cam`` (2 or 3) from the velodyne pose (4, 4) -> (RGB (H, W, 3) uint8,
    depth Z (H, W) float32 m with inf for sky, raw class (H, W) uint16 with 0 for sky)."""
    pose = np.asarray(velo_pose, dtype=np.float64)
    cam_to_world = pose @ np.linalg.inv(calib.Tr4)
    centre = cam_to_world[:3, :3] @ camera_centre_cam0(calib, cam) + cam_to_world[:3, 3]
    d_world = transform_points(_pixel_rays_cached(cfg), cam_to_world[:3, :3])
    t_hit, prim, normals = scene.cast(centre, d_world)
    hit = prim >= 0
    h, w = cfg.height, cfg.width
    colour = np.empty((h * w, 3), dtype=np.float32)

    # sky: gradient on the elevation of the ray in the world frame
    sky = np.flatnonzero(~hit)
    if len(sky):
        ds = d_world[sky]
        s = np.clip(ds[:, 2] / np.linalg.norm(ds, axis=1), 0.0, 1.0) ** 0.6
        horizon = np.asarray(cfg.sky_horizon, dtype=np.float32)
        zenith = np.asarray(cfg.sky_zenith, dtype=np.float32)
        colour[sky] = horizon + s[:, None] * (zenith - horizon)

    idx = np.flatnonzero(hit)
    tri = prim[idx]
    p_world = centre + d_world[idx].astype(np.float64) * t_hit[idx, None]
    tex = np.zeros(len(idx), dtype=np.float32)
    for k, (freq, amp) in enumerate(cfg.texture_octaves):
        tex += amp * value_noise(p_world, freq, cfg.texture_seed + k)
    tex /= max(sum(a for _, a in cfg.texture_octaves), 1e-9)
    sun = np.asarray(cfg.sun_dir, dtype=np.float32)
    sun /= np.linalg.norm(sun)
    n, lam = _lambert(normals[idx], d_world[idx], sun)
    if cfg.shadows:
        lit = np.flatnonzero(lam > 0)
        if len(lit):
            o = p_world[lit] + 0.02 * n[lit]
            shade = scene.occluded(o, np.broadcast_to(sun, o.shape), t_far=500.0)
            lam[lit[shade]] = 0.0
    _shade(colour, idx, scene.tri_albedo, tri, tex, lam, np.float32(cfg.ambient), np.float32(cfg.sun),
           np.float32(cfg.texture_contrast))  # fmt: skip

    noise = rng.standard_normal(colour.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
    rgb = _to_srgb8(colour, noise).reshape(h, w, 3)
    depth = np.full(h * w, np.inf, dtype=np.float32)
    depth[idx] = t_hit[idx]  # rays have z = 1 in the camera frame: the hit parameter is Z
    semantic = np.zeros(h * w, dtype=np.uint16)
    semantic[idx] = scene.tri_class[tri]
    return rgb, depth.reshape(h, w), semantic.reshape(h, w)


def render_stereo(
    scene: MeshScene,
    velo_pose: np.ndarray,
    cfg: StereoConfig,
    rng: np.random.Generator,
    calib: Calib | None = None,
) -> StereoFrame:
    """Render the rectified pair at one velodyne pose (4, 4) -> ``StereoFrame``."""
    calib = kitti_calib(cfg) if calib is None else calib
    left, depth, semantic = render_view(scene, velo_pose, calib, 2, cfg, rng)
    right, _, _ = render_view(scene, velo_pose, calib, 3, cfg, rng)
    disparity = np.zeros_like(depth)
    ok = np.isfinite(depth) & (depth > 0)
    disparity[ok] = calib.focal * calib.baseline / depth[ok]
    return StereoFrame(left=left, right=right, disparity=disparity, semantic=semantic, depth=depth)


def disparity_to_png16(disparity: np.ndarray) -> np.ndarray:
    """Float disparity (H, W) px -> uint16 ``round(d * 256)`` (KITTI stereo), 0 = invalid."""
    d = np.asarray(disparity, dtype=np.float64)
    out = np.rint(np.where(np.isfinite(d) & (d > 0), d, 0.0) * 256.0)
    return np.clip(out, 0, 65535).astype(np.uint16)
