"""SemanticKITTI / KITTI-odometry file formats (docs/ARCHITECTURE.md, *Formats*).

Every reader validates sizes and names the file in its error; every writer is atomic.
"""

from perception.io.calib import (
    CALIB_KEYS,
    Calib,
    calib_from_fields,
    format_calib_text,
    nominal_kitti_calib,
    parse_calib_fields,
    parse_calib_text,
    read_calib,
    validate_calib,
    write_calib,
)
from perception.io.image import image_size, read_disparity_png, read_image, write_image
from perception.io.poses import (
    cam_poses_from_velo,
    read_poses,
    read_times,
    velo_poses,
    write_poses,
    write_times,
)
from perception.io.scan import (
    join_label,
    read_labels,
    read_scan,
    scan_point_count,
    split_label,
    write_labels,
    write_scan,
)
from perception.io.sequence import (
    DEFAULT_IMAGE_SIZE,
    KITTI_IMAGE_SIZES,
    VOXEL_EXTS,
    Sequence,
    find_sequence_dir,
    kitti_image_size,
    normalise_seq,
)
from perception.io.voxels import (
    VOXEL_ORIGIN,
    VOXEL_SHAPE,
    VOXEL_SIZE,
    read_voxel_bits,
    read_voxel_labels,
    voxel_centres,
    write_voxel_bits,
    write_voxel_labels,
)

__all__ = [
    "CALIB_KEYS", "Calib", "format_calib_text", "parse_calib_text", "read_calib", "write_calib",
    "parse_calib_fields", "calib_from_fields", "validate_calib", "nominal_kitti_calib",
    "image_size", "read_disparity_png", "read_image", "write_image",
    "cam_poses_from_velo", "read_poses", "read_times", "velo_poses", "write_poses", "write_times",
    "join_label", "read_labels", "read_scan", "scan_point_count", "split_label", "write_labels",
    "write_scan",
    "DEFAULT_IMAGE_SIZE", "KITTI_IMAGE_SIZES", "VOXEL_EXTS", "Sequence", "find_sequence_dir",
    "kitti_image_size", "normalise_seq",
    "VOXEL_ORIGIN", "VOXEL_SHAPE", "VOXEL_SIZE", "read_voxel_bits", "read_voxel_labels",
    "voxel_centres", "write_voxel_bits", "write_voxel_labels",
]  # fmt: skip
