"""SemanticKITTI-style scene-completion ground truth from accumulated synthetic scans.

For a voxel frame i (every 5th frame), all scans of the sequence whose sensor lies within
``window_m`` of frame i's sensor (past and future, including revisits) are moved into frame
i's velodyne frame and voxelised in the 256 x 256 x 32 grid at 0.2 m (x [0, 51.2), y [-25.6,
25.6), z [-2, 4.4); ``perception.io.voxels``). Each scan contributes only its points at
``scan_min_range_m``..``scan_max_range_m`` from its own sensor (as the SemanticKITTI
voxelizer: 2.5-70 m).

* ``label``: per voxel the raw class most of its points carry (majority, instance bits
  stripped; ties go to the lower raw id), 0 = empty.
* ``bin``: occupancy of the current scan alone (same range limits).
* ``occluded``: the voxel's centre-to-current-sensor line passes through an occupied
  ``label`` voxel; occupied voxels count as occluded, as in the voxelizer.
* ``invalid``: unoccupied and hidden in that way from the current sensor *and* from every
  accumulated sensor position tested (a subset of the window's sensor positions, about
  ``visibility_spacing_m`` apart along the trajectory).

Visibility is approximate, by a spherical z-buffer per sensor position (documented in
docs/DATA.md): every occupied voxel is splatted into an azimuth/elevation depth map at
``angle_res_deg`` with its angular footprint (a sphere of ``occluder_radius`` voxels), and a
query voxel is hidden when the map holds an occluder more than ``margin`` voxels nearer than
its centre along its direction. Occluders outside the grid are not known (transparent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from perception.io.voxels import VOXEL_ORIGIN, VOXEL_SHAPE, VOXEL_SIZE
from perception.labels import CLASSES
from perception.synth.lidar import transform_points

__all__ = [
    "VoxelGTConfig",
    "VoxelGT",
    "WorldScan",
    "to_world_scan",
    "scan_occupancy",
    "accumulate_labels",
    "hidden_from",
    "visibility_masks",
    "voxel_ground_truth",
    "sensor_voxel",
    "window_frames",
    "spaced_subset",
]

_RAW_IDS = np.array(sorted({c.raw for c in CLASSES}), dtype=np.uint16)
_RAW_TO_COMPACT = np.zeros(1 << 16, dtype=np.uint8)  # unknown raw ids -> 0 (unlabelled)
_RAW_TO_COMPACT[_RAW_IDS] = np.arange(len(_RAW_IDS), dtype=np.uint8)
_N_COMPACT = len(_RAW_IDS)


@dataclass(frozen=True)
class VoxelGTConfig:
    """How the voxel ground truth is accumulated and its visibility masks computed."""

    every: int = 5  # a voxel frame every this many frames (SemanticKITTI: 5)
    window_m: float = 70.0  # accumulate scans whose sensor lies within this distance
    scan_stride: int = 1  # use every k-th scan of the window (1 = all, like SemanticKITTI)
    scan_min_range_m: float = 2.5
    scan_max_range_m: float = 70.0
    visibility_spacing_m: float = 10.0  # sensor positions tested for .invalid: ~this apart
    angle_res_deg: float = 0.15  # z-buffer bin size
    occluder_radius: float = 0.6  # voxels; angular footprint of an occupied voxel
    margin: float = 1.0  # voxels; an occluder must be this much nearer than the query

    def __post_init__(self) -> None:
        for name in ("every", "scan_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"VoxelGTConfig.{name} must be >= 1")
        if not 0 <= self.scan_min_range_m < self.scan_max_range_m:
            raise ValueError("VoxelGTConfig: need 0 <= scan_min_range_m < scan_max_range_m")
        if min(self.window_m, self.visibility_spacing_m) < 0:
            raise ValueError("VoxelGTConfig: window_m and visibility_spacing_m must be >= 0")
        if self.angle_res_deg <= 0 or self.occluder_radius <= 0:
            raise ValueError("VoxelGTConfig: angle_res_deg and occluder_radius must be > 0")


@dataclass(frozen=True)
class VoxelGT:
    """One frame's voxel files, each (256, 256, 32) indexed [i, j, k] = [x, y, z]:
    ``bin``/``invalid``/``occluded`` bool, ``label`` uint16 raw ids (0 = empty)."""

    bin: np.ndarray
    label: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray


@dataclass(frozen=True)
class WorldScan:
    """A scan reduced for accumulation: ``xyz`` (N, 3) float32 world metres (points within
    the range limits only), ``cls`` (N,) uint8 compact class index, ``pose`` (4, 4) the
    velodyne pose it was taken from."""

    xyz: np.ndarray
    cls: np.ndarray
    pose: np.ndarray


def to_world_scan(
    points: np.ndarray, labels: np.ndarray, velo_pose: np.ndarray, cfg: VoxelGTConfig
) -> WorldScan:
    """(N, >=3) velodyne points + (N,) uint32 labels + (4, 4) pose -> ``WorldScan``."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3])
    r2 = np.einsum("ij,ij->i", pts, pts)
    keep = (r2 >= np.float32(cfg.scan_min_range_m**2)) & (r2 <= np.float32(cfg.scan_max_range_m**2))
    pose = np.asarray(velo_pose, dtype=np.float64)
    # float32 world coordinates: ~0.1 mm precision at 1 km, far below the 0.2 m voxels
    xyz = transform_points(pts[keep], pose[:3, :3], pose[:3, 3])
    cls = _RAW_TO_COMPACT[np.asarray(labels, dtype=np.uint32)[keep] & 0xFFFF]
    return WorldScan(xyz=xyz, cls=cls, pose=pose)


def _voxel_index(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) velodyne metres -> (flat index (M,) int64, which of the N are inside)."""
    ijk = np.floor((np.asarray(xyz, dtype=np.float64)[:, :3] - VOXEL_ORIGIN) / VOXEL_SIZE).astype(
        np.int64
    )
    inside = np.all((ijk >= 0) & (ijk < VOXEL_SHAPE), axis=1)
    ijk = ijk[inside]
    flat = (ijk[:, 0] * VOXEL_SHAPE[1] + ijk[:, 1]) * VOXEL_SHAPE[2] + ijk[:, 2]
    return flat, inside


def scan_occupancy(points: np.ndarray, cfg: VoxelGTConfig = VoxelGTConfig()) -> np.ndarray:
    """The ``.bin`` of one scan: (N, >=3) velodyne points -> bool (256, 256, 32) occupancy of
    its points within the range limits."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    r = np.linalg.norm(pts, axis=1)
    flat, _ = _voxel_index(pts[(r >= cfg.scan_min_range_m) & (r <= cfg.scan_max_range_m)])
    occ = np.zeros(int(np.prod(VOXEL_SHAPE)), dtype=bool)
    occ[flat] = True
    return occ.reshape(VOXEL_SHAPE)


@numba.njit(cache=True)
def _accumulate(xyz, cls, rot, trans, slot_of, counts, n_used, ox, oy, oz, inv_size, nx, ny, nz):  # noqa: ANN001, ANN202
    """Move world points into the target frame and add their class to their voxel's counts.
    ``slot_of`` maps flat voxel -> row of ``counts`` (-1 = none yet). Returns the new
    number of used rows, or -1 when ``counts`` is full (caller grows it and retries)."""
    cap = counts.shape[0]
    for n in range(xyz.shape[0]):
        x = xyz[n, 0]
        y = xyz[n, 1]
        z = xyz[n, 2]
        px = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z + trans[0]
        py = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z + trans[1]
        pz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z + trans[2]
        i = int(math.floor((px - ox) * inv_size))
        j = int(math.floor((py - oy) * inv_size))
        k = int(math.floor((pz - oz) * inv_size))
        if i < 0 or i >= nx or j < 0 or j >= ny or k < 0 or k >= nz:
            continue
        flat = (i * ny + j) * nz + k
        s = slot_of[flat]
        if s < 0:
            if n_used >= cap:
                return -1
            s = n_used
            slot_of[flat] = s
            n_used += 1
        counts[s, cls[n]] += 1
    return n_used


def accumulate_labels(
    scans: list[WorldScan], target_pose: np.ndarray, capacity: int = 1 << 18
) -> np.ndarray:
    """Majority raw label per voxel of the target frame's grid from accumulated scans ->
    uint16 (256, 256, 32), 0 = no points (or only unlabelled ones). ``capacity`` is the
    first guess of occupied voxels (doubled and redone when exceeded)."""
    inv = np.linalg.inv(np.asarray(target_pose, dtype=np.float64))
    rot, trans = np.ascontiguousarray(inv[:3, :3]), np.ascontiguousarray(inv[:3, 3])
    ox, oy, oz = VOXEL_ORIGIN
    while True:
        slot_of = np.full(int(np.prod(VOXEL_SHAPE)), -1, dtype=np.int32)
        counts = np.zeros((capacity, _N_COMPACT), dtype=np.uint32)
        n_used = 0
        for scan in scans:
            n_used = _accumulate(scan.xyz, scan.cls, rot, trans, slot_of, counts, n_used,
                                 ox, oy, oz, 1.0 / VOXEL_SIZE, *VOXEL_SHAPE)  # fmt: skip
            if n_used < 0:
                break
        if n_used >= 0:
            return _majority(slot_of, counts[:n_used])
        capacity *= 2


def _majority(slot_of: np.ndarray, counts: np.ndarray) -> np.ndarray:
    counts = counts.copy()
    counts[:, 0] = 0  # unlabelled points never win a voxel (raw 0 means "empty")
    best = counts.argmax(axis=1)  # first maximum: the lower raw id wins a tie
    best[counts.max(axis=1) == 0] = 0
    label = np.zeros(slot_of.shape, dtype=np.uint16)
    occupied = slot_of >= 0
    label[occupied] = _RAW_IDS[best[slot_of[occupied]]]
    return label.reshape(VOXEL_SHAPE)


@numba.njit(cache=True)
def _splat(occ, s, res, radius):  # noqa: ANN001, ANN202
    """Spherical z-buffer (n_el, n_az) of occupied voxel centres (M, 3) int seen from s."""
    n_az = int(math.ceil(2.0 * math.pi / res))
    n_el = int(math.ceil(math.pi / res)) + 1
    depth = np.full((n_el, n_az), np.inf, dtype=np.float32)
    half_pi = 0.5 * math.pi
    for m in range(occ.shape[0]):
        cx = occ[m, 0] + 0.5 - s[0]
        cy = occ[m, 1] + 0.5 - s[1]
        cz = occ[m, 2] + 0.5 - s[2]
        r = math.sqrt(cx * cx + cy * cy + cz * cz)
        if r <= radius:
            continue  # the sensor sits inside this voxel: it occludes nothing meaningful
        az = math.atan2(cy, cx)
        el = math.asin(cz / r)
        half = math.asin(radius / r)
        b0 = max(int(math.floor((el - half + half_pi) / res)), 0)
        b1 = min(int(math.floor((el + half + half_pi) / res)), n_el - 1)
        lat = abs(el) + half
        if lat >= half_pi - 1e-6:
            a0, a1 = 0, n_az - 1
        else:
            ah = min(half / math.cos(lat), math.pi)
            a0 = int(math.floor((az - ah + math.pi) / res))
            a1 = int(math.floor((az + ah + math.pi) / res))
            if a1 - a0 >= n_az:
                a0, a1 = 0, n_az - 1
        rf = np.float32(r)
        for b in range(b0, b1 + 1):
            for a in range(a0, a1 + 1):
                aa = a % n_az
                if rf < depth[b, aa]:
                    depth[b, aa] = rf
    return depth


@numba.njit(cache=True)
def _query(q, s, depth, res, margin):  # noqa: ANN001, ANN202
    n_el, n_az = depth.shape
    out = np.zeros(q.shape[0], dtype=np.bool_)
    half_pi = 0.5 * math.pi
    for m in range(q.shape[0]):
        cx = q[m, 0] + 0.5 - s[0]
        cy = q[m, 1] + 0.5 - s[1]
        cz = q[m, 2] + 0.5 - s[2]
        r = math.sqrt(cx * cx + cy * cy + cz * cz)
        if r <= margin:
            continue  # next to the sensor: nothing can lie in between
        b = min(max(int(math.floor((math.asin(cz / r) + half_pi) / res)), 0), n_el - 1)
        a = int(math.floor((math.atan2(cy, cx) + math.pi) / res)) % n_az
        out[m] = depth[b, a] < r - margin
    return out


def sensor_voxel(target_pose: np.ndarray, sensor_pose: np.ndarray) -> np.ndarray:
    """(3,) position of ``sensor_pose``'s origin in continuous voxel units of the target grid
    (voxel (i, j, k) spans [i, i+1) etc.). The target's own sensor is (0, 128, 10)."""
    rel = np.linalg.inv(np.asarray(target_pose, dtype=np.float64)) @ np.asarray(
        sensor_pose, dtype=np.float64
    )
    return (rel[:3, 3] - VOXEL_ORIGIN) / VOXEL_SIZE


def hidden_from(
    occupied: np.ndarray,
    query_ijk: np.ndarray,
    sensor_vox: np.ndarray,
    cfg: VoxelGTConfig = VoxelGTConfig(),
) -> np.ndarray:
    """Bool (Q,): is the line from each query voxel (Q, 3) int to ``sensor_vox`` (3,) voxel
    units blocked by an occupied voxel of ``occupied`` (256, 256, 32) bool? (z-buffer test)"""
    occ = np.argwhere(occupied).astype(np.int32)
    res = math.radians(cfg.angle_res_deg)
    s = np.asarray(sensor_vox, dtype=np.float64)
    depth = _splat(occ, s, res, cfg.occluder_radius)
    return _query(np.ascontiguousarray(query_ijk, dtype=np.int32), s, depth, res, cfg.margin)


def visibility_masks(
    label: np.ndarray, sensors_vox: list[np.ndarray], cfg: VoxelGTConfig = VoxelGTConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """(occluded, invalid) bool (256, 256, 32) from the accumulated labels and sensor
    positions in voxel units; ``sensors_vox[0]`` must be the current sensor."""
    occupied = np.asarray(label) != 0
    occ = np.argwhere(occupied).astype(np.int32)
    res = math.radians(cfg.angle_res_deg)
    all_ijk = np.indices(VOXEL_SHAPE, dtype=np.int32).reshape(3, -1).T
    s0 = np.asarray(sensors_vox[0], dtype=np.float64)
    hidden0 = _query(all_ijk, s0, _splat(occ, s0, res, cfg.occluder_radius), res, cfg.margin)
    occluded = hidden0.reshape(VOXEL_SHAPE) | occupied
    still = np.flatnonzero(hidden0 & ~occupied.reshape(-1))  # candidates for invalid
    for s in sensors_vox[1:]:
        if len(still) == 0:
            break
        s = np.asarray(s, dtype=np.float64)
        h = _query(all_ijk[still], s, _splat(occ, s, res, cfg.occluder_radius), res, cfg.margin)
        still = still[h]
    invalid = np.zeros(occupied.size, dtype=bool)
    invalid[still] = True
    return occluded, invalid.reshape(VOXEL_SHAPE)


def spaced_subset(positions: np.ndarray, spacing_m: float) -> list[int]:
    """Indices into ``positions`` (N, 3) m, in order, each at least ``spacing_m`` from the
    previously chosen one (the first is always chosen)."""
    chosen: list[int] = []
    last = None
    for n, p in enumerate(np.asarray(positions, dtype=np.float64)):
        if last is None or np.linalg.norm(p - last) >= spacing_m:
            chosen.append(n)
            last = p
    return chosen


def window_frames(positions: np.ndarray, frame: int, cfg: VoxelGTConfig) -> np.ndarray:
    """Frames (sorted int array) whose sensor lies within ``cfg.window_m`` of ``frame``'s,
    thinned to every ``scan_stride``-th (the frame itself always kept). ``positions`` (N, 3)."""
    pos = np.asarray(positions, dtype=np.float64)
    d = np.linalg.norm(pos - pos[frame], axis=1)
    near = np.flatnonzero(d <= cfg.window_m)
    if cfg.scan_stride > 1:
        near = near[(near - frame) % cfg.scan_stride == 0]
    return near


def voxel_ground_truth(
    current_points: np.ndarray,
    target_pose: np.ndarray,
    scans: list[WorldScan],
    cfg: VoxelGTConfig = VoxelGTConfig(),
) -> VoxelGT:
    """All four voxel files of one frame: the current scan (N, >=3) velodyne points, its
    pose (4, 4), and the accumulated ``WorldScan``s (the current one among them)."""
    label = accumulate_labels(scans, target_pose)
    target_pose = np.asarray(target_pose, dtype=np.float64)
    current = sensor_voxel(target_pose, target_pose)
    positions = np.array([s.pose[:3, 3] for s in scans]).reshape(-1, 3)
    chosen = spaced_subset(positions, cfg.visibility_spacing_m)
    others = [sensor_voxel(target_pose, scans[c].pose) for c in chosen]
    occluded, invalid = visibility_masks(label, [current, *others], cfg)
    return VoxelGT(
        bin=scan_occupancy(current_points, cfg), label=label, invalid=invalid, occluded=occluded
    )
