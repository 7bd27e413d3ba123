"""Scene-completion voxel files (``voxels/NNNNNN.{bin,invalid,occluded,label}``).

Grid 256 x 256 x 32 (x, y, z), flat order x slowest, z fastest: ``flat = (i*256 + j)*32 + k``.
``.bin``/``.invalid``/``.occluded`` pack one bit per voxel, the first voxel of each byte in
the most significant bit (numpy's default ``packbits`` order). ``.label`` holds little-endian
uint16 raw SemanticKITTI ids, 0 = empty.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_bytes
from perception.io._util import read_bytes, short_name

__all__ = [
    "VOXEL_SHAPE",
    "VOXEL_SIZE",
    "VOXEL_ORIGIN",
    "read_voxel_bits",
    "write_voxel_bits",
    "read_voxel_labels",
    "write_voxel_labels",
    "voxel_centres",
]

VOXEL_SHAPE: tuple[int, int, int] = (256, 256, 32)
VOXEL_SIZE = 0.2  # metres
VOXEL_ORIGIN = (0.0, -25.6, -2.0)  # lower corner (x, y, z) of voxel (0, 0, 0), velodyne frame
_N_VOXELS = VOXEL_SHAPE[0] * VOXEL_SHAPE[1] * VOXEL_SHAPE[2]


def read_voxel_bits(path: str | Path) -> np.ndarray:
    """Read a bit-packed voxel file -> bool (256, 256, 32) indexed [i, j, k] = [x, y, z]."""
    data = read_bytes(path)
    expected = _N_VOXELS // 8
    if len(data) != expected:
        raise ValueError(
            f"{short_name(path)} has {len(data)} bytes, expected {expected} "
            f"(one bit per voxel of {VOXEL_SHAPE})"
        )
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))  # bitorder="big": MSB first
    return bits.astype(bool).reshape(VOXEL_SHAPE)


def write_voxel_bits(path: str | Path, arr: np.ndarray) -> None:
    """Write a (256, 256, 32) array (non-zero = set) bit-packed, MSB first, atomically."""
    a = np.asarray(arr)
    if a.shape != VOXEL_SHAPE:
        raise ValueError(f"write_voxel_bits expects shape {VOXEL_SHAPE}, got {a.shape}")
    atomic_write_bytes(path, np.packbits((a != 0).reshape(-1)).tobytes())


def read_voxel_labels(path: str | Path) -> np.ndarray:
    """Read a voxel label file -> uint16 (256, 256, 32) raw ids, indexed [i, j, k]."""
    data = read_bytes(path)
    expected = _N_VOXELS * 2
    if len(data) != expected:
        raise ValueError(
            f"{short_name(path)} has {len(data)} bytes, expected {expected} "
            f"(uint16 per voxel of {VOXEL_SHAPE})"
        )
    return np.frombuffer(data, dtype="<u2").astype(np.uint16).reshape(VOXEL_SHAPE)


def write_voxel_labels(path: str | Path, arr: np.ndarray) -> None:
    """Write (256, 256, 32) raw ids as little-endian uint16, atomically."""
    a = np.asarray(arr)
    if a.shape != VOXEL_SHAPE:
        raise ValueError(f"write_voxel_labels expects shape {VOXEL_SHAPE}, got {a.shape}")
    if a.size and (a.min() < 0 or int(a.max()) > 0xFFFF):
        raise ValueError("write_voxel_labels: ids must fit in uint16")
    atomic_write_bytes(path, np.ascontiguousarray(a, dtype="<u2").tobytes())


def voxel_centres(i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Voxel indices -> (N, 3) centres in metres (velodyne frame)."""
    idx = np.stack([np.asarray(i), np.asarray(j), np.asarray(k)], axis=-1).astype(np.float64)
    return np.asarray(VOXEL_ORIGIN) + (idx + 0.5) * VOXEL_SIZE
