"""One SemanticKITTI sequence folder, opened lazily.

``Sequence(root, "08")`` finds ``root/sequences/08`` (or ``root/08``, or ``root`` itself when it
is the sequence folder) and lists frames from ``velodyne/*.bin``. Frame ids are the integer
file stems (``000005.bin`` -> 5). Files are read on demand; nothing is cached but the
calibration, poses and image size.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from perception.io.calib import Calib, read_calib
from perception.io.image import image_size, read_image
from perception.io.poses import read_poses, read_times, velo_poses
from perception.io.scan import read_labels, read_scan, scan_point_count
from perception.io.voxels import read_voxel_bits, read_voxel_labels

__all__ = [
    "Sequence", "KITTI_IMAGE_SIZES", "DEFAULT_IMAGE_SIZE", "kitti_image_size",
    "find_sequence_dir", "VOXEL_EXTS",
]  # fmt: skip

# image_2 size (W, H) keyed by the colour camera's focal length (reference table, section 4).
KITTI_IMAGE_SIZES: dict[float, tuple[int, int]] = {
    718.856: (1241, 376),  # 00-02, 13-21
    721.5377: (1242, 375),  # 03
    707.0912: (1226, 370),  # 04-12
}
DEFAULT_IMAGE_SIZE: tuple[int, int] = (1241, 376)
VOXEL_EXTS: tuple[str, ...] = ("bin", "label", "invalid", "occluded")


def kitti_image_size(focal: float) -> tuple[int, int]:
    """image_2's (W, H) for a colour-camera focal length in pixels (``Calib.focal``): the KITTI
    size within 0.01 px of it, else ``DEFAULT_IMAGE_SIZE``."""
    for f, size in KITTI_IMAGE_SIZES.items():
        if abs(focal - f) < 1e-2:
            return size
    return DEFAULT_IMAGE_SIZE


def normalise_seq(seq: str | int) -> str:
    """'8', 8 or '08' -> '08'; other names are kept as given."""
    s = str(seq).strip()
    return f"{int(s):02d}" if s.isdigit() else s


def find_sequence_dir(root: str | Path, seq: str | int) -> Path:
    """The folder of sequence ``seq`` under a data set root (``root/sequences/XX`` or ``root/XX``)."""
    root = Path(root)
    name = normalise_seq(seq)
    for cand in (root / "sequences" / name, root / "dataset" / "sequences" / name, root / name):
        if cand.is_dir():
            return cand
    if root.name == name and (root / "velodyne").is_dir():
        return root
    raise FileNotFoundError(f"sequence {name} not found under {root} (looked for sequences/{name})")


def _frame_ids(folder: Path, suffix: str) -> tuple[int, ...]:
    if not folder.is_dir():
        return ()
    ids = []
    for p in folder.iterdir():
        if p.suffix == suffix and p.stem.isdigit():
            ids.append(int(p.stem))
    return tuple(sorted(ids))


class Sequence:
    """Lazy access to one sequence's files. Frame arguments are frame ids (ints)."""

    def __init__(self, root: str | Path, seq: str | int) -> None:
        self.name = normalise_seq(seq)
        self.path = find_sequence_dir(root, seq)

    def __repr__(self) -> str:
        return f"Sequence({str(self.path)!r}, frames={len(self.frames)})"

    # -- listing ------------------------------------------------------------------------------
    @cached_property
    def frames(self) -> tuple[int, ...]:
        """Frame ids that have a scan (``velodyne/NNNNNN.bin``), ascending."""
        return _frame_ids(self.path / "velodyne", ".bin")

    @cached_property
    def voxel_frames(self) -> tuple[int, ...]:
        """Frame ids with any ``voxels/NNNNNN.{bin,label,invalid,occluded}`` file, ascending."""
        ids: set[int] = set()
        for ext in VOXEL_EXTS:
            ids.update(_frame_ids(self.path / "voxels", f".{ext}"))
        return tuple(sorted(ids))

    # -- paths --------------------------------------------------------------------------------
    def scan_path(self, i: int) -> Path:
        return self.path / "velodyne" / f"{i:06d}.bin"

    def label_path(self, i: int) -> Path:
        return self.path / "labels" / f"{i:06d}.label"

    def voxel_path(self, i: int, ext: str = "label") -> Path:
        if ext not in VOXEL_EXTS:
            raise ValueError(f"voxel file kind must be one of {VOXEL_EXTS}, got {ext!r}")
        return self.path / "voxels" / f"{i:06d}.{ext}"

    def image_path(self, i: int, cam: int = 2) -> Path:
        return self.path / f"image_{cam}" / f"{i:06d}.png"

    @property
    def calib_path(self) -> Path:
        return self.path / "calib.txt"

    @property
    def poses_path(self) -> Path:
        return self.path / "poses.txt"

    @property
    def times_path(self) -> Path:
        return self.path / "times.txt"

    # -- sequence-wide files ------------------------------------------------------------------
    @cached_property
    def calib(self) -> Calib:
        return read_calib(self.calib_path)

    @cached_property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) cam0 poses from poses.txt."""
        return read_poses(self.poses_path)

    @cached_property
    def velo_poses(self) -> np.ndarray:
        """(N, 4, 4) velodyne-frame poses (world = velodyne frame of scan 0)."""
        return velo_poses(self.poses, self.calib)

    @cached_property
    def times(self) -> np.ndarray:
        return read_times(self.times_path)

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of image_2: from the first image if any, else the KITTI size for this focal
        length (from calib.txt), else 1241 x 376."""
        folder = self.path / "image_2"
        if folder.is_dir():
            first = sorted(folder.glob("*.png"))
            if first:
                return image_size(first[0])
        if self.calib_path.is_file():
            return kitti_image_size(self.calib.focal)
        return DEFAULT_IMAGE_SIZE

    # -- per-frame files ----------------------------------------------------------------------
    def scan(self, i: int) -> np.ndarray:
        """(N, 4) float32 points of frame ``i``."""
        return read_scan(self.scan_path(i))

    def n_points(self, i: int) -> int:
        return scan_point_count(self.scan_path(i))

    def labels(self, i: int) -> np.ndarray:
        """(N,) uint32 labels of frame ``i``, checked against the scan's point count."""
        return read_labels(self.label_path(i), n_points=self.n_points(i))

    def voxel_labels(self, i: int) -> np.ndarray:
        return read_voxel_labels(self.voxel_path(i, "label"))

    def voxel_invalid(self, i: int) -> np.ndarray:
        return read_voxel_bits(self.voxel_path(i, "invalid"))

    def voxel_occluded(self, i: int) -> np.ndarray:
        return read_voxel_bits(self.voxel_path(i, "occluded"))

    def voxel_input(self, i: int) -> np.ndarray:
        return read_voxel_bits(self.voxel_path(i, "bin"))

    def image(self, i: int, cam: int = 2) -> np.ndarray:
        """(H, W, 3) uint8 RGB of ``image_<cam>/NNNNNN.png``."""
        return read_image(self.image_path(i, cam))
