"""KITTI ``calib.txt``: projection matrices P0..P3 and the velodyne -> cam0 transform Tr.

Five lines ``KEY: v1 ... v12`` (row-major 3x4). P_i maps points in the rectified cam0 frame
(x right, y down, z forward) to pixels of camera i; Tr maps velodyne points to rectified cam0.
A velodyne point reaches pixels as ``P_i . Tr . X`` (Tr first).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_text
from perception.io._util import short_name

__all__ = [
    "Calib",
    "read_calib",
    "write_calib",
    "parse_calib_text",
    "format_calib_text",
    "CALIB_KEYS",
]

CALIB_KEYS: tuple[str, ...] = ("P0", "P1", "P2", "P3", "Tr")
# Other spellings seen in KITTI-family files for the velodyne -> camera transform.
_TR_ALIASES = ("Tr_velo_to_cam", "Tr_velo_cam")


def _as34(name: str, m: np.ndarray) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape == (4, 4):
        a = a[:3]
    if a.shape != (3, 4):
        raise ValueError(f"Calib.{name} must be (3, 4), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"Calib.{name} contains NaN or inf")
    a = a.copy()
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Calib:
    """One sequence's calibration; all matrices (3, 4) float64 (read-only arrays)."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    Tr: np.ndarray

    def __post_init__(self) -> None:
        for key in CALIB_KEYS:
            object.__setattr__(self, key, _as34(key, getattr(self, key)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Calib):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in CALIB_KEYS)

    def __hash__(self) -> int:
        return hash(tuple(getattr(self, k).tobytes() for k in CALIB_KEYS))

    def P(self, cam: int) -> np.ndarray:
        """Projection matrix (3, 4) of camera ``cam`` (0..3)."""
        if cam not in (0, 1, 2, 3):
            raise ValueError(f"camera must be 0..3, got {cam}")
        return getattr(self, f"P{cam}")

    @property
    def Tr4(self) -> np.ndarray:
        """Velodyne -> rectified cam0 as a homogeneous (4, 4) matrix."""
        t = np.eye(4)
        t[:3] = self.Tr
        return t

    @property
    def focal(self) -> float:
        """Focal length of the colour camera in pixels (P2[0, 0])."""
        return float(self.P2[0, 0])

    @property
    def baseline(self) -> float:
        """Colour pair baseline in metres, (P2[0,3] - P3[0,3]) / fx (cam3 lies right of cam2)."""
        return float((self.P2[0, 3] - self.P3[0, 3]) / self.P2[0, 0])

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) of the colour camera in pixels."""
        return float(self.P2[0, 2]), float(self.P2[1, 2])

    def velo_to_cam0(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) velodyne points (m) -> (N, 3) rectified cam0 points (m)."""
        return _affine(_points3(xyz), self.Tr)

    def cam0_to_velo(self, xyz_cam: np.ndarray) -> np.ndarray:
        """(N, 3) rectified cam0 points (m) -> (N, 3) velodyne points (m)."""
        return _affine(_points3(xyz_cam), np.linalg.inv(self.Tr4)[:3])

    def project(self, xyz_velo: np.ndarray, cam: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """Velodyne points (N, 3) -> (uv (N, 2) pixels, depth (N,) metres) in camera ``cam``.

        Depth is the third homogeneous coordinate of ``P . Tr . X`` (distance along the
        optical axis, metres). Points with depth <= 0 get uv = NaN.
        """
        uvw = _affine(_points3(xyz_velo), self.P(cam) @ self.Tr4)
        depth = uvw[:, 2]
        uv = np.full((len(depth), 2), np.nan)
        ok = depth > 0
        uv[ok] = uvw[ok, :2] / depth[ok, None]
        return uv, depth


def _affine(xyz: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(N, 3) points through the rows of a (r, 4) affine matrix -> (N, r).

    Element-wise rather than a BLAS matmul: an inner dimension of 3 gains nothing from BLAS,
    and its threads stall badly when the machine is busy.
    """
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return np.stack([r[0] * x + r[1] * y + r[2] * z + r[3] for r in m], axis=1)


def _points3(xyz: np.ndarray) -> np.ndarray:
    a = np.asarray(xyz, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 3:
        raise ValueError(f"expected (N, 3) points, got shape {a.shape}")
    return a[:, :3]


def parse_calib_text(text: str, source: str = "calib") -> Calib:
    """Parse the text of a ``calib.txt`` -> ``Calib``. ``source`` names it in errors."""
    values: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if ":" not in line:
            raise ValueError(
                f"{source} line {lineno}: expected 'KEY: 12 numbers', got {line[:40]!r}"
            )
        key, rest = line.split(":", 1)
        key = key.strip()
        if key in _TR_ALIASES:
            key = "Tr"
        if key not in CALIB_KEYS:
            continue  # other keys (e.g. R0_rect in raw KITTI) are not used by the odometry set
        try:
            nums = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(
                f"{source} line {lineno}: {key} has a value that is not a number"
            ) from None
        if nums.size != 12:
            raise ValueError(f"{source} line {lineno}: {key} has {nums.size} values, expected 12")
        if key in values:
            raise ValueError(f"{source} line {lineno}: {key} given twice")
        values[key] = nums.reshape(3, 4)
    missing = [k for k in CALIB_KEYS if k not in values]
    if missing:
        raise ValueError(
            f"{source}: missing key(s) {', '.join(missing)} (need {' '.join(CALIB_KEYS)})"
        )
    return Calib(**values)


def format_calib_text(calib: Calib) -> str:
    """The ``calib.txt`` text for ``calib`` (``%.12e``, one key per line)."""
    lines = []
    for key in CALIB_KEYS:
        vals = " ".join(f"{v:.12e}" for v in getattr(calib, key).reshape(-1))
        lines.append(f"{key}: {vals}")
    return "\n".join(lines) + "\n"


def read_calib(path: str | Path) -> Calib:
    """Read a ``calib.txt`` file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return parse_calib_text(p.read_text(encoding="utf-8", errors="replace"), source=short_name(p))


def write_calib(path: str | Path, calib: Calib) -> None:
    """Write ``calib`` as a ``calib.txt``, atomically."""
    atomic_write_text(path, format_calib_text(calib))
