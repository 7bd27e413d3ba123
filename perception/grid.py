"""The BEV grid geometry (``GridSpec``) shared by every stage.

Convention: velodyne frame x forward, y left. The map is drawn with forward to the right:
``col = floor((x - x_min) / res)`` and ``row = rows - 1 - floor((y - y_min) / res)``, i.e. the
ROS row ``floor((y - y_min) / res)`` counted from the top. Every cell is half-open in both
axes ([x0, x0 + res) x [y0, y0 + res)), so a point lands in the same cell whether a consumer
computes the ROS row or this image row (``ros_row`` converts).
The default covers the SemanticKITTI scene-completion volume (x [0, 51.2), y [-25.6, 25.6),
0.2 m cells -> 256 x 256) so BEV cells line up 1:1 with the voxel ground truth; voxel index j
(y from the car's right) is BEV row ``rows - 1 - j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GridSpec", "DEFAULT_GRID"]


@dataclass(frozen=True)
class GridSpec:
    """Extent in metres (velodyne frame) and cell size in metres of a BEV grid."""

    x_min: float = 0.0
    x_max: float = 51.2
    y_min: float = -25.6
    y_max: float = 25.6
    resolution: float = 0.2

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError(f"GridSpec.resolution must be > 0, got {self.resolution}")
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise ValueError(f"GridSpec extent is empty: {self}")

    @property
    def rows(self) -> int:
        return int(round((self.y_max - self.y_min) / self.resolution))

    @property
    def cols(self) -> int:
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of arrays on this grid."""
        return (self.rows, self.cols)

    def scaled(self, factor: int) -> GridSpec:
        """The same extent with cells ``factor`` times larger (e.g. 2: 0.2 m -> 0.4 m)."""
        if factor < 1 or self.rows % factor or self.cols % factor:
            raise ValueError(f"grid {self.shape} cannot be pooled by factor {factor}")
        return GridSpec(self.x_min, self.x_max, self.y_min, self.y_max, self.resolution * factor)

    def xy_to_cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metres (velodyne x, y) -> integer (row, col); may lie outside the grid."""
        col = np.floor((np.asarray(x, dtype=np.float64) - self.x_min) / self.resolution)
        ros = np.floor((np.asarray(y, dtype=np.float64) - self.y_min) / self.resolution)
        return (self.rows - 1 - ros).astype(np.int64), col.astype(np.int64)

    def ros_row(self, row: np.ndarray | int) -> np.ndarray:
        """Image row (row 0 = y_max) <-> ROS row (row 0 = y_min); its own inverse."""
        return self.rows - 1 - np.asarray(row)

    def ros_cell(self, cell: tuple[int, int]) -> tuple[int, int]:
        """Image (row, col) <-> ROS (row, col): the cell ``floor((y - y_min) / res)``,
        ``floor((x - x_min) / res)`` a ROS consumer computes."""
        return int(self.ros_row(int(cell[0]))), int(cell[1])

    def cell_to_xy(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) -> metres (x, y) of the cell centre."""
        x = self.x_min + (np.asarray(col, dtype=np.float64) + 0.5) * self.resolution
        y = self.y_max - (np.asarray(row, dtype=np.float64) + 0.5) * self.resolution
        return x, y

    def contains(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Bool: which (row, col) lie inside the grid."""
        row, col = np.asarray(row), np.asarray(col)
        return (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)

    def to_dict(self) -> dict[str, float]:
        return {
            "x_min": self.x_min,
            "x_max": self.x_max,
            "y_min": self.y_min,
            "y_max": self.y_max,
            "resolution": self.resolution,
        }

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> GridSpec:
        return cls(**{k: float(d[k]) for k in ("x_min", "x_max", "y_min", "y_max", "resolution")})


DEFAULT_GRID = GridSpec()
