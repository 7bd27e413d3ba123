"""Lidar scans (``velodyne/*.bin``) and per-point labels (``labels/*.label``).

Scan: little-endian float32 rows of (x, y, z, remission), metres in the velodyne frame
(x forward, y left, z up), no header, N = size / 16. Labels: little-endian uint32 per point,
lower 16 bits the raw semantic id, upper 16 bits the instance id.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_bytes
from perception.io._util import read_bytes, short_name

__all__ = [
    "read_scan",
    "write_scan",
    "scan_point_count",
    "read_labels",
    "write_labels",
    "split_label",
    "join_label",
]

_SCAN_DTYPE = np.dtype("<f4")
_LABEL_DTYPE = np.dtype("<u4")


def scan_point_count(path: str | Path) -> int:
    """Number of points in a scan file from its size alone (no read); validates the size."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    size = p.stat().st_size
    if size % 16:
        raise ValueError(
            f"{short_name(p)} has {size} bytes, not a multiple of 16 (4 float32 per point)"
        )
    return size // 16


def read_scan(path: str | Path) -> np.ndarray:
    """Read a scan -> (N, 4) float32 (x, y, z in metres, remission 0..1)."""
    data = read_bytes(path)
    if len(data) % 16:
        raise ValueError(
            f"{short_name(path)} has {len(data)} bytes, not a multiple of 16 (4 float32 per point)"
        )
    return np.frombuffer(data, dtype=_SCAN_DTYPE).reshape(-1, 4).astype(np.float32)


def write_scan(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 4) points (x, y, z, remission) as little-endian float32, atomically."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"write_scan expects (N, 4) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"write_scan: points for {short_name(path)} contain NaN or inf")
    atomic_write_bytes(path, np.ascontiguousarray(pts, dtype=_SCAN_DTYPE).tobytes())


def read_labels(path: str | Path, n_points: int | None = None) -> np.ndarray:
    """Read per-point labels -> (N,) uint32; checks the count against ``n_points`` if given."""
    data = read_bytes(path)
    if len(data) % 4:
        raise ValueError(f"{short_name(path)} has {len(data)} bytes, not a multiple of 4 (uint32)")
    labels = np.frombuffer(data, dtype=_LABEL_DTYPE).astype(np.uint32)
    if n_points is not None and len(labels) != n_points:
        raise ValueError(
            f"{short_name(path)} has {len(labels)} entries, scan has {n_points} points"
        )
    return labels


def write_labels(path: str | Path, labels: np.ndarray) -> None:
    """Write (N,) labels (semantic | instance << 16) as little-endian uint32, atomically."""
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"write_labels expects (N,) labels, got shape {lab.shape}")
    if lab.size and (lab.min() < 0 or int(lab.max()) > 0xFFFFFFFF):
        raise ValueError("write_labels: labels must fit in uint32")
    atomic_write_bytes(path, np.ascontiguousarray(lab, dtype=_LABEL_DTYPE).tobytes())


def split_label(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint32 labels -> (semantic raw id uint16 = v & 0xFFFF, instance id uint16 = v >> 16)."""
    lab = np.asarray(labels).astype(np.uint32)
    return (lab & 0xFFFF).astype(np.uint16), (lab >> 16).astype(np.uint16)


def join_label(semantic: np.ndarray, instance: np.ndarray | int = 0) -> np.ndarray:
    """Inverse of ``split_label``: semantic + (instance << 16) as uint32."""
    sem = np.asarray(semantic).astype(np.uint32)
    inst = np.asarray(instance).astype(np.uint32)
    if np.any(sem > 0xFFFF) or np.any(inst > 0xFFFF):
        raise ValueError("join_label: semantic and instance ids must fit in 16 bits")
    return sem | (inst << 16)
