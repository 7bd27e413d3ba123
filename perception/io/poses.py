"""``poses.txt`` (cam0 poses, 12 floats per line) and ``times.txt`` (seconds per frame).

Line i of poses.txt is the row-major 3x4 pose of cam0 at frame i in cam0 of frame 0. The
velodyne-frame pose is ``T_velo = Tr^-1 . P . Tr`` (world = velodyne frame of scan 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_text
from perception.io._util import short_name
from perception.io.calib import Calib

__all__ = [
    "read_poses",
    "write_poses",
    "velo_poses",
    "cam_poses_from_velo",
    "read_times",
    "write_times",
]


def _read_lines(path: str | Path) -> list[str]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return p.read_text(encoding="utf-8", errors="replace").splitlines()


def read_poses(path: str | Path) -> np.ndarray:
    """Read poses.txt -> (N, 4, 4) float64 homogeneous cam0 poses."""
    rows = []
    for lineno, line in enumerate(_read_lines(path), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{short_name(path)} line {lineno}: a value is not a number") from None
        if len(vals) != 12:
            raise ValueError(f"{short_name(path)} line {lineno}: {len(vals)} values, expected 12")
        rows.append(vals)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


def _as_poses(poses: np.ndarray) -> np.ndarray:
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"expected poses of shape (N, 4, 4) or (N, 3, 4), got {a.shape}")
    if a.shape[1] == 3:
        full = np.tile(np.eye(4), (len(a), 1, 1))
        full[:, :3] = a
        a = full
    return a


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) or (N, 3, 4) poses as poses.txt (``%.12e``), atomically."""
    a = _as_poses(poses)
    lines = [" ".join(f"{v:.12e}" for v in p[:3].reshape(-1)) for p in a]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def velo_poses(cam_poses: np.ndarray, calib: Calib) -> np.ndarray:
    """Cam0 poses (N, 4, 4) -> velodyne poses ``Tr^-1 . P . Tr`` (N, 4, 4)."""
    tr = calib.Tr4
    return np.linalg.inv(tr) @ _as_poses(cam_poses) @ tr


def cam_poses_from_velo(velo: np.ndarray, calib: Calib) -> np.ndarray:
    """Velodyne poses (N, 4, 4) -> cam0 poses ``Tr . T . Tr^-1`` (what poses.txt stores)."""
    tr = calib.Tr4
    return tr @ _as_poses(velo) @ np.linalg.inv(tr)


def read_times(path: str | Path) -> np.ndarray:
    """Read times.txt -> (N,) float64 seconds since the first frame."""
    out = []
    for lineno, line in enumerate(_read_lines(path), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 1:
            raise ValueError(f"{short_name(path)} line {lineno}: {len(parts)} values, expected 1")
        try:
            out.append(float(parts[0]))
        except ValueError:
            raise ValueError(
                f"{short_name(path)} line {lineno}: {parts[0]!r} is not a number"
            ) from None
    return np.asarray(out, dtype=np.float64)


def write_times(path: str | Path, times: np.ndarray) -> None:
    """Write (N,) seconds as times.txt (``%.6e`` per line), atomically."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"write_times expects (N,) times, got shape {t.shape}")
    atomic_write_text(path, "".join(f"{v:.6e}\n" for v in t))
