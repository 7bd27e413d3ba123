"""KITTI ``calib.txt``: projection matrices P0..P3 and the velodyne -> cam0 transform Tr.

Also read: the KITTI object layout (``R0_rect`` + ``Tr_velo_to_cam``; R0 is applied) and the raw
layout (``calib_cam_to_cam`` + ``calib_velo_to_cam``), see ``parse_calib_fields``.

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
    "parse_calib_fields",
    "calib_from_fields",
    "validate_calib",
    "nominal_kitti_calib",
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


# Raw KITTI (calib_cam_to_cam.txt + calib_velo_to_cam.txt) spellings of the same matrices.
_RAW_P = {f"P_rect_0{i}": f"P{i}" for i in range(4)}
_SHAPES = {"R0_rect": (3, 3), "R_rect_00": (3, 3), "R": (3, 3), "T": (3,)}


def parse_calib_fields(text: str, source: str = "calib") -> dict[str, np.ndarray]:
    """The matrices of a KITTI calibration text -> {"P0".."P3", "Tr"?, "R0"?} (float64).

    Accepted layouts, also concatenated (a client may send the two raw files as one):

    * odometry ``calib.txt``: ``P0..P3`` and ``Tr`` (velodyne -> rectified cam0); ``Tr`` may be
      absent (the colour odometry calibration has none);
    * object ``calib/XXXXXX.txt``: ``P0..P3``, ``R0_rect`` (3x3) and ``Tr_velo_to_cam``, which
      maps velodyne points to the *unrectified* cam0, so the rectifying rotation is returned
      as ``R0`` (``calib_from_fields`` applies it);
    * raw ``calib_cam_to_cam.txt`` (``P_rect_00..03``, ``R_rect_00``) and
      ``calib_velo_to_cam.txt`` (``R`` 3x3, ``T`` 3).

    Unknown keys (``K_02``, ``Tr_imu_to_velo``, ``calib_time``, ...) are ignored.
    ValueError naming ``source``, the line and the key for anything malformed.
    """
    values: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if ":" not in line:
            raise ValueError(
                f"{source} line {lineno}: expected 'KEY: numbers', got {line[:40]!r}"
            )
        key, rest = line.split(":", 1)
        key = key.strip()
        key = "Tr" if key in _TR_ALIASES else _RAW_P.get(key, key)
        if key not in (*CALIB_KEYS, *_SHAPES):
            continue
        try:
            nums = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(
                f"{source} line {lineno}: {key} has a value that is not a number"
            ) from None
        shape = _SHAPES.get(key, (3, 4))
        if nums.size != int(np.prod(shape)):
            raise ValueError(
                f"{source} line {lineno}: {key} has {nums.size} values, expected "
                f"{int(np.prod(shape))}"
            )
        if key in values:
            raise ValueError(f"{source} line {lineno}: {key} given twice")
        values[key] = nums.reshape(shape)
    if "R" in values or "T" in values:
        if not ("R" in values and "T" in values):
            raise ValueError(f"{source}: calib_velo_to_cam needs both R and T")
        if "Tr" in values:
            raise ValueError(f"{source}: both Tr and R/T given for the velodyne -> camera transform")
        values["Tr"] = np.column_stack([values.pop("R"), values.pop("T")])
    rect = [k for k in ("R0_rect", "R_rect_00") if k in values]
    if len(rect) > 1:
        raise ValueError(f"{source}: both R0_rect and R_rect_00 given")
    if rect:
        values["R0"] = values.pop(rect[0])
    missing = [k for k in ("P0", "P1", "P2", "P3") if k not in values]
    if missing:
        raise ValueError(
            f"{source}: missing key(s) {', '.join(missing)} (need P0..P3, and Tr for a scan)"
        )
    return values


def calib_from_fields(
    fields: dict[str, np.ndarray], source: str = "calib", default_tr: np.ndarray | None = None
) -> Calib:
    """Matrices from ``parse_calib_fields`` -> ``Calib``: the rectifying rotation ``R0`` (object
    and raw layouts) is folded into Tr (``Tr = R0 . Tr``, so Tr maps to the rectified cam0 as
    in the odometry layout); a missing Tr is ``default_tr`` when given, else a ValueError."""
    tr = fields.get("Tr")
    if tr is None:
        if default_tr is None:
            raise ValueError(f"{source}: missing key Tr (the velodyne -> camera transform)")
        tr = np.asarray(default_tr, np.float64)
    elif "R0" in fields:
        tr = fields["R0"] @ tr
    return Calib(P0=fields["P0"], P1=fields["P1"], P2=fields["P2"], P3=fields["P3"], Tr=tr)


def parse_calib_text(text: str, source: str = "calib") -> Calib:
    """Parse a KITTI calibration text (any layout of ``parse_calib_fields``) -> ``Calib``; Tr
    is required. ``source`` names it in errors."""
    return calib_from_fields(parse_calib_fields(text, source), source)


def nominal_kitti_calib() -> Calib:
    """A KITTI-like calibration: the colour pair of KITTI odometry sequence 03 (fx = fy =
    721.5377 px, principal point (609.5593, 172.854) px, baseline 0.5327 m) with the nominal
    velodyne mount (axes swapped to the camera's, velodyne 0.27 m behind and 0.08 m above
    cam0). The service uses it when a request sends no calibration, and its Tr when a
    stereo-only calibration has none; the synthetic rig (``perception.synth.stereo``) is the
    same camera."""
    k = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])

    def proj(tx: float) -> np.ndarray:
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3] = tx
        return p

    tr = np.zeros((3, 4))
    tr[:, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    tr[:, 3] = (0.0, -0.08, -0.27)
    return Calib(P0=proj(0.0), P1=proj(-387.5744), P2=proj(44.85728), P3=proj(-339.5242), Tr=tr)


def validate_calib(calib: Calib, source: str = "calib", check_tr: bool = True) -> None:
    """Refuse geometry no camera has, naming the key: ValueError for values beyond 1e7, a
    colour camera without positive focal lengths or with a singular K, P3 not to the right of P2
    (baseline <= 0 or over 10 m), and (``check_tr``) a Tr whose rotation is not a rotation
    (orthonormal to 1e-2, determinant +1) or whose translation is over 100 m."""
    for key in CALIB_KEYS:
        m = getattr(calib, key)
        if np.abs(m).max() > 1e7:
            raise ValueError(f"{source}: {key} has values beyond 1e7 ({np.abs(m).max():.3g})")
    for key in ("P2", "P3"):
        p = getattr(calib, key)
        if not (p[0, 0] > 0 and p[1, 1] > 0):
            raise ValueError(
                f"{source}: {key} needs positive focal lengths, got fx {p[0, 0]:g}, fy {p[1, 1]:g}"
            )
        k = p[:, :3]
        if np.linalg.cond(k) > 1e12 or abs(k[2, 2]) < 1e-9:
            raise ValueError(f"{source}: {key}'s camera matrix K is singular")
    if not abs(calib.P2[0, 0] - calib.P3[0, 0]) <= 1e-3 * calib.P2[0, 0]:
        raise ValueError(
            f"{source}: P2 and P3 have different focal lengths ({calib.P2[0, 0]:g} vs "
            f"{calib.P3[0, 0]:g}): not a rectified pair"
        )
    b = calib.baseline
    if not (0 < b <= 10):
        raise ValueError(
            f"{source}: P3 must lie right of P2 with a baseline in (0, 10] m, got {b:g} m "
            "(P2 and P3 swapped?)"
        )
    if check_tr:
        r, t = calib.Tr[:, :3], calib.Tr[:, 3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-2) or np.linalg.det(r) <= 0:
            raise ValueError(
                f"{source}: Tr's 3x3 part is not a rotation (orthonormal, determinant +1)"
            )
        if np.linalg.norm(t) > 100:
            raise ValueError(f"{source}: Tr's translation is {np.linalg.norm(t):.3g} m (over 100)")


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
