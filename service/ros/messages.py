"""numpy <-> ROS 2 messages, for rclpy's message classes and rosbags' alike.

Reading works on any object with the messages' field names (rclpy messages, rosbags
dataclasses): ``sensor_msgs/PointCloud2``, ``Image``, ``CameraInfo``, ``geometry_msgs/
PoseStamped``. Writing goes through a ``MessageKit``: the message classes of one binding plus
how that binding wants a ``uint8[]`` / ``int8[]`` field filled (rclpy: ``array.array``, fast;
rosbags: numpy arrays). Every constructor is called with all fields as keywords, which both
bindings accept.

Conventions: points are metres in the cloud's frame (the grid's velodyne frame: x forward,
y left, z up); grids are ``(H, W)`` arrays in ROS order (row 0 at y_min, ``service.schemas``);
stamps are integer nanoseconds.

Errors: bad messages raise ``ValueError`` with a one-line reason naming the field or encoding.
"""

from __future__ import annotations

import array
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from perception.grid import GridSpec
from perception.io import Calib

__all__ = [
    "MessageKit",
    "rclpy_kit",
    "rosbags_kit",
    "POINTFIELD_DTYPES",
    "stamp_ns",
    "time_msg",
    "header_msg",
    "cloud_to_arrays",
    "arrays_to_cloud",
    "image_to_rgb",
    "image_to_ids",
    "rgb_to_image",
    "ids_to_image",
    "camera_info_projection",
    "camera_info_msg",
    "calib_from_projections",
    "occupancy_grid_msg",
    "occupancy_grid_values",
    "path_msg",
    "path_points",
    "pose_stamped_msg",
    "compressed_png_msg",
]

POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8",
}  # fmt: skip
"""``sensor_msgs/PointField`` datatype constant -> numpy type code (INT8 .. FLOAT64)."""
_CODE_TO_DATATYPE = {v: k for k, v in POINTFIELD_DTYPES.items()}
_INTENSITY_NAMES = ("intensity", "remission", "i", "reflectance")


@dataclass(frozen=True)
class MessageKit:
    """The message classes of one binding (rclpy or rosbags) and its array adapters.

    ``u8(bytes)`` / ``i8(ndarray)`` / ``f64(ndarray)`` turn data into what a ``uint8[]`` /
    ``int8[]`` / ``float64[N]`` field of that binding takes.
    """

    name: str
    Time: Any
    Header: Any
    PointField: Any
    PointCloud2: Any
    Image: Any
    CameraInfo: Any
    RegionOfInterest: Any
    CompressedImage: Any
    OccupancyGrid: Any
    MapMetaData: Any
    Path: Any
    PoseStamped: Any
    Pose: Any
    Point: Any
    Quaternion: Any
    u8: Callable[[bytes], Any]
    i8: Callable[[np.ndarray], Any]
    f64: Callable[[np.ndarray], Any]


def _array_u8(data: bytes) -> array.array:
    out = array.array("B")
    out.frombytes(data)
    return out


def _array_i8(values: np.ndarray) -> array.array:
    out = array.array("b")
    out.frombytes(np.ascontiguousarray(values, dtype=np.int8).tobytes())
    return out


def rclpy_kit() -> MessageKit:
    """The kit of rclpy's generated message classes (needs the ``[ros]`` extra).

    Arrays are filled through ``array.array`` (1.6 MB in ~1 ms; assigning a numpy array to a
    sequence field is checked element by element and takes ~0.5 s)."""
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
    from nav_msgs.msg import MapMetaData, OccupancyGrid, Path
    from sensor_msgs.msg import (
        CameraInfo,
        CompressedImage,
        Image,
        PointCloud2,
        PointField,
        RegionOfInterest,
    )
    from std_msgs.msg import Header

    return MessageKit(
        name="rclpy", Time=Time, Header=Header, PointField=PointField, PointCloud2=PointCloud2,
        Image=Image, CameraInfo=CameraInfo, RegionOfInterest=RegionOfInterest,
        CompressedImage=CompressedImage, OccupancyGrid=OccupancyGrid, MapMetaData=MapMetaData,
        Path=Path, PoseStamped=PoseStamped, Pose=Pose, Point=Point, Quaternion=Quaternion,
        u8=_array_u8, i8=_array_i8, f64=lambda a: np.asarray(a, np.float64),
    )  # fmt: skip


def rosbags_kit(typestore: Any | None = None) -> MessageKit:
    """The kit of a rosbags typestore's message classes (default: ROS 2 Jazzy's types)."""
    if typestore is None:
        from rosbags.typesys import Stores, get_typestore

        typestore = get_typestore(Stores.ROS2_JAZZY)
    t = typestore.types
    return MessageKit(
        name="rosbags",
        Time=t["builtin_interfaces/msg/Time"],
        Header=t["std_msgs/msg/Header"],
        PointField=t["sensor_msgs/msg/PointField"],
        PointCloud2=t["sensor_msgs/msg/PointCloud2"],
        Image=t["sensor_msgs/msg/Image"],
        CameraInfo=t["sensor_msgs/msg/CameraInfo"],
        RegionOfInterest=t["sensor_msgs/msg/RegionOfInterest"],
        CompressedImage=t["sensor_msgs/msg/CompressedImage"],
        OccupancyGrid=t["nav_msgs/msg/OccupancyGrid"],
        MapMetaData=t["nav_msgs/msg/MapMetaData"],
        Path=t["nav_msgs/msg/Path"],
        PoseStamped=t["geometry_msgs/msg/PoseStamped"],
        Pose=t["geometry_msgs/msg/Pose"],
        Point=t["geometry_msgs/msg/Point"],
        Quaternion=t["geometry_msgs/msg/Quaternion"],
        u8=lambda b: np.frombuffer(b, np.uint8).copy(),
        i8=lambda a: np.ascontiguousarray(a, dtype=np.int8).reshape(-1).copy(),
        f64=lambda a: np.asarray(a, np.float64).copy(),
    )


# -- stamps and headers ----------------------------------------------------------------------
def stamp_ns(header: Any) -> int:
    """A ``std_msgs/Header``'s stamp as integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def time_msg(kit: MessageKit, ns: int) -> Any:
    """Integer nanoseconds -> ``builtin_interfaces/Time``."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return kit.Time(sec=sec, nanosec=nanosec)


def header_msg(kit: MessageKit, ns: int, frame_id: str) -> Any:
    return kit.Header(stamp=time_msg(kit, ns), frame_id=frame_id)


def _buffer(data: Any) -> np.ndarray:
    """A message's ``uint8[]`` field (array.array, bytes, numpy, list) -> flat uint8 view."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype.itemsize == 1 else data
    if isinstance(data, list):
        return np.asarray(data, np.uint8)
    return np.frombuffer(data, np.uint8)


# -- PointCloud2 -----------------------------------------------------------------------------
def _field_dtype(field: Any, bigendian: bool) -> np.dtype:
    code = POINTFIELD_DTYPES.get(int(field.datatype))
    if code is None:
        raise ValueError(
            f"PointCloud2 field '{field.name}' has datatype {field.datatype}, not one of 1..8"
        )
    return np.dtype(code).newbyteorder(">" if bigendian else "<")


def cloud_to_arrays(
    msg: Any, label_field: str | None = "label"
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """``sensor_msgs/PointCloud2`` -> (points (N, 4) float32 x, y, z, intensity (0 when the
    cloud has none), metres in the cloud's frame; labels (N,) uint32 from ``label_field`` or
    None when the cloud has no such field; number of points dropped for non-finite x, y, z).

    Needs float32/float64 fields ``x``, ``y``, ``z`` (count 1); the label field may be any
    integer type (or a float holding integers). Row padding (``row_step``) and big-endian
    clouds are handled. ValueError naming the problem otherwise.
    """
    fields = {str(f.name): f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        have = ", ".join(fields) or "none"
        raise ValueError(
            f"PointCloud2 lacks field(s) {', '.join(missing)} (it has: {have}); need float32 "
            "x, y, z in metres"
        )
    big = bool(msg.is_bigendian)
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    n = width * height
    buf = _buffer(msg.data)
    if n == 0:
        return np.zeros((0, 4), np.float32), (None if label_field not in fields else
                                               np.zeros(0, np.uint32)), 0
    row_step = int(msg.row_step) if int(msg.row_step) > 0 else width * step
    if step <= 0 or row_step < width * step:
        raise ValueError(
            f"PointCloud2 point_step {step} / row_step {row_step} cannot hold {width} points a row"
        )
    if buf.size < (height - 1) * row_step + width * step:
        raise ValueError(
            f"PointCloud2 data has {buf.size} bytes, {height} x {width} points of {step} bytes "
            f"(row_step {row_step}) need {(height - 1) * row_step + width * step}"
        )
    names, formats, offsets = [], [], []
    wanted = ["x", "y", "z"]
    intensity = next((k for k in _INTENSITY_NAMES if k in fields), None)
    if intensity is not None:
        wanted.append(intensity)
    if label_field and label_field in fields:
        wanted.append(label_field)
    for name in wanted:
        f = fields[name]
        if int(f.count) != 1:
            raise ValueError(f"PointCloud2 field '{name}' has count {f.count}, expected 1")
        dt = _field_dtype(f, big)
        if name in ("x", "y", "z") and dt.kind != "f":
            raise ValueError(
                f"PointCloud2 field '{name}' is {dt.name}, expected float32 or float64 metres"
            )
        if int(f.offset) + dt.itemsize > step:
            raise ValueError(
                f"PointCloud2 field '{name}' at offset {f.offset} overruns point_step {step}"
            )
        names.append(name)
        formats.append(dt)
        offsets.append(int(f.offset))
    if height > 1 and row_step != width * step:
        rows = np.lib.stride_tricks.as_strided(buf, shape=(height, width * step),
                                               strides=(row_step, 1))
        flat = np.ascontiguousarray(rows).reshape(-1)
    else:
        flat = buf[: n * step]
    rec = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    pts = np.frombuffer(flat.tobytes() if not flat.flags.c_contiguous else flat, dtype=rec,
                        count=n)
    out = np.empty((n, 4), np.float32)
    out[:, 0] = pts["x"]
    out[:, 1] = pts["y"]
    out[:, 2] = pts["z"]
    out[:, 3] = pts[intensity] if intensity is not None else 0.0
    labels = None
    if label_field and label_field in fields:
        raw = pts[label_field]
        if raw.dtype.kind == "f":
            if not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)) or np.any(raw < 0):
                raise ValueError(
                    f"PointCloud2 label field '{label_field}' is {raw.dtype.name} with values "
                    "that are not non-negative integers"
                )
        elif raw.dtype.kind == "i" and raw.size and int(raw.min()) < 0:
            raise ValueError(
                f"PointCloud2 label field '{label_field}' holds negative values "
                f"(down to {int(raw.min())})"
            )
        labels = raw.astype(np.uint32)
    finite = np.isfinite(out[:, :3]).all(axis=1)
    dropped = int(n - np.count_nonzero(finite))
    if dropped:
        out = out[finite]
        labels = labels[finite] if labels is not None else None
    return out, labels, dropped


def arrays_to_cloud(
    kit: MessageKit,
    points: np.ndarray,
    labels: np.ndarray | None,
    header: Any,
    label_field: str = "label",
    label_dtype: str = "u4",
) -> Any:
    """(N, 3|4) float points (metres) and optional (N,) labels -> an unordered PointCloud2
    (height 1) with float32 x, y, z, intensity and the label field (``label_dtype``)."""
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.column_stack([pts, np.zeros(len(pts), np.float32)])
    names, formats = ["x", "y", "z", "intensity"], ["<f4"] * 4
    if labels is not None:
        if np.shape(labels) != (len(pts),):
            raise ValueError(f"labels must be ({len(pts)},), got {np.shape(labels)}")
        names.append(label_field)
        formats.append("<" + label_dtype)
    rec = np.dtype({"names": names, "formats": formats})
    arr = np.empty(len(pts), rec)
    for i, name in enumerate(("x", "y", "z", "intensity")):
        arr[name] = pts[:, i]
    if labels is not None:
        arr[label_field] = np.asarray(labels)
    offsets: dict[str, Any] = dict(rec.fields or {})
    fields = [
        kit.PointField(name=name, offset=int(offsets[name][1]),
                       datatype=_CODE_TO_DATATYPE[np.dtype(fmt).str[1:]], count=1)
        for name, fmt in zip(names, formats, strict=True)
    ]  # fmt: skip
    return kit.PointCloud2(
        header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
        point_step=rec.itemsize, row_step=rec.itemsize * len(pts), data=kit.u8(arr.tobytes()),
        is_dense=True,
    )  # fmt: skip


# -- images ----------------------------------------------------------------------------------
_COLOUR = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)),
           "bgra8": (4, (2, 1, 0)), "mono8": (1, (0, 0, 0)), "8UC1": (1, (0, 0, 0)),
           "8UC3": (3, (2, 1, 0))}  # fmt: skip
_IDS = {"mono8": "u1", "8UC1": "u1", "mono16": "u2", "16UC1": "u2", "32SC1": "i4"}


def _image_rows(msg: Any, channels: int, itemsize: int, what: str) -> np.ndarray:
    """(H, W * channels * itemsize) uint8 rows of an Image, honouring ``step``."""
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f"{what} image is {w}x{h} px (empty)")
    row = w * channels * itemsize
    step = int(msg.step) if int(msg.step) > 0 else row
    buf = _buffer(msg.data)
    if step < row or buf.size < (h - 1) * step + row:
        raise ValueError(
            f"{what} image {w}x{h} '{msg.encoding}' needs {h} rows of {row} bytes (step "
            f"{step}), got {buf.size} bytes"
        )
    if step == row:
        return buf[: h * row].reshape(h, row)
    return np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))


def image_to_rgb(msg: Any, what: str = "colour") -> np.ndarray:
    """``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, 8UC3 as BGR, mono8 expanded) -> (H, W, 3)
    uint8 RGB."""
    enc = str(msg.encoding)
    if enc not in _COLOUR:
        raise ValueError(
            f"{what} image encoding '{enc}' is not supported (use one of "
            f"{', '.join(_COLOUR)})"
        )
    channels, order = _COLOUR[enc]
    rows = _image_rows(msg, channels, 1, what)
    img = rows.reshape(int(msg.height), int(msg.width), channels)
    return np.ascontiguousarray(img[:, :, list(order)])


def image_to_ids(msg: Any, what: str = "labels") -> np.ndarray:
    """A single-channel id image (mono8, 8UC1, mono16, 16UC1, 32SC1) -> (H, W) int64 ids."""
    enc = str(msg.encoding)
    if enc not in _IDS:
        raise ValueError(
            f"{what} image encoding '{enc}' is not supported: send per-pixel class ids as "
            f"one of {', '.join(_IDS)}"
        )
    dt = np.dtype(_IDS[enc]).newbyteorder(">" if bool(msg.is_bigendian) else "<")
    rows = _image_rows(msg, 1, dt.itemsize, what)
    ids = np.ascontiguousarray(rows).view(dt).reshape(int(msg.height), int(msg.width))
    if ids.size and int(ids.min()) < 0:
        raise ValueError(f"{what} image holds negative ids (down to {int(ids.min())})")
    return ids.astype(np.int64)


def rgb_to_image(kit: MessageKit, rgb: np.ndarray, header: Any, encoding: str = "rgb8") -> Any:
    """(H, W, 3) uint8 RGB -> ``sensor_msgs/Image`` in rgb8 or bgr8."""
    a = np.asarray(rgb, np.uint8)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {a.shape}")
    if encoding == "bgr8":
        a = a[:, :, ::-1]
    elif encoding != "rgb8":
        raise ValueError(f"encoding must be rgb8 or bgr8, got {encoding!r}")
    a = np.ascontiguousarray(a)
    return kit.Image(header=header, height=a.shape[0], width=a.shape[1], encoding=encoding,
                     is_bigendian=0, step=a.shape[1] * 3, data=kit.u8(a.tobytes()))


def ids_to_image(kit: MessageKit, ids: np.ndarray, header: Any, encoding: str = "mono8") -> Any:
    """(H, W) class ids -> a mono8 or mono16 ``sensor_msgs/Image``."""
    if encoding not in ("mono8", "mono16"):
        raise ValueError(f"encoding must be mono8 or mono16, got {encoding!r}")
    a = np.ascontiguousarray(ids, dtype="<u1" if encoding == "mono8" else "<u2")
    return kit.Image(header=header, height=a.shape[0], width=a.shape[1], encoding=encoding,
                     is_bigendian=0, step=a.shape[1] * a.itemsize, data=kit.u8(a.tobytes()))


# -- calibration -----------------------------------------------------------------------------
def camera_info_projection(msg: Any, what: str = "camera_info") -> tuple[np.ndarray, tuple[int, int]]:
    """``sensor_msgs/CameraInfo`` -> (P (3, 4) float64, image size (W, H) px). ValueError for an
    uncalibrated camera (P all zero, or fx / fy not positive)."""
    flat = np.asarray(msg.p, np.float64).reshape(-1)
    if flat.size != 12:
        raise ValueError(f"{what}: P has {flat.size} values, expected 12")
    p = flat.reshape(3, 4)
    if not np.all(np.isfinite(p)) or not (p[0, 0] > 0 and p[1, 1] > 0):
        raise ValueError(
            f"{what}: the projection matrix P is not calibrated (fx {p[0, 0]:g}, fy {p[1, 1]:g})"
        )
    return p, (int(msg.width), int(msg.height))


def camera_info_msg(kit: MessageKit, P: np.ndarray, size: tuple[int, int], header: Any) -> Any:
    """A rectified camera's ``CameraInfo``: P (3, 4), K = P[:, :3], R = I, no distortion."""
    p = np.asarray(P, np.float64).reshape(3, 4)
    return kit.CameraInfo(
        header=header, height=int(size[1]), width=int(size[0]), distortion_model="plumb_bob",
        d=kit.f64(np.zeros(5)), k=kit.f64(p[:, :3].reshape(-1)), r=kit.f64(np.eye(3).reshape(-1)),
        p=kit.f64(p.reshape(-1)), binning_x=0, binning_y=0,
        roi=kit.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )  # fmt: skip


def calib_from_projections(left_p: np.ndarray, right_p: np.ndarray | None,
                           velo_to_camera: np.ndarray) -> Calib:
    """The pipeline's ``Calib`` from rectified ROS projections: P2 = the left camera's P, P3 =
    the right one's (its ``P[0, 3] = -fx * baseline`` gives the baseline; without a right camera
    the nominal KITTI baseline 0.5327 m), Tr = ``velo_to_camera`` (3, 4): velodyne -> the
    rectified frame the left P projects from (KITTI: cam0). P0 / P1 are P2 / P3 without the
    left camera's own offset (unused by the pipeline)."""
    p2 = np.asarray(left_p, np.float64).reshape(3, 4)
    if right_p is None:
        p3 = p2.copy()
        p3[0, 3] -= p2[0, 0] * 0.5327
    else:
        p3 = np.asarray(right_p, np.float64).reshape(3, 4)
    p0 = p2.copy()
    p0[:, 3] = 0.0
    p1 = p3.copy()
    p1[:, 3] -= p2[:, 3]
    return Calib(P0=p0, P1=p1, P2=p2, P3=p3, Tr=np.asarray(velo_to_camera, np.float64))


# -- outputs ---------------------------------------------------------------------------------
def occupancy_grid_msg(kit: MessageKit, values: np.ndarray, grid: GridSpec, header: Any,
                       load_ns: int | None = None) -> Any:
    """(H, W) int8 in ROS order (row 0 at y_min; -1 unknown, 0..100) -> ``nav_msgs/
    OccupancyGrid`` with origin (x_min, y_min, 0), no rotation, ``grid.resolution`` m cells."""
    v = np.asarray(values)
    if v.shape != grid.shape:
        raise ValueError(f"grid values have shape {v.shape}, the grid is {grid.shape}")
    stamp = header.stamp if load_ns is None else time_msg(kit, load_ns)
    origin = kit.Pose(position=kit.Point(x=float(grid.x_min), y=float(grid.y_min), z=0.0),
                      orientation=kit.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    info = kit.MapMetaData(map_load_time=stamp, resolution=float(grid.resolution),
                           width=grid.cols, height=grid.rows, origin=origin)
    return kit.OccupancyGrid(header=header, info=info, data=kit.i8(v.reshape(-1)))


def occupancy_grid_values(msg: Any) -> np.ndarray:
    """``nav_msgs/OccupancyGrid`` -> (height, width) int8 in its row order (ROS: row 0 at
    origin.y)."""
    data = msg.data
    flat = (np.asarray(data, np.int8) if isinstance(data, list | np.ndarray)
            else np.frombuffer(data, np.int8))
    h, w = int(msg.info.height), int(msg.info.width)
    if flat.size != h * w:
        raise ValueError(f"OccupancyGrid has {flat.size} values for {h} x {w} cells")
    return flat.reshape(h, w)


def _quaternion(kit: MessageKit, yaw: float) -> Any:
    return kit.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def pose_stamped_msg(kit: MessageKit, x: float, y: float, header: Any, yaw: float = 0.0) -> Any:
    """A ``geometry_msgs/PoseStamped`` at (x, y, 0) m heading ``yaw`` rad (about z)."""
    return kit.PoseStamped(header=header, pose=kit.Pose(
        position=kit.Point(x=float(x), y=float(y), z=0.0), orientation=_quaternion(kit, yaw)))


def path_msg(kit: MessageKit, xy: np.ndarray, header: Any) -> Any:
    """(K, 2) path points (metres, the grid's frame) -> ``nav_msgs/Path``; each pose faces the
    next point (the last one keeps the heading before it), stamps and frame from ``header``."""
    pts = np.asarray(xy, np.float64).reshape(-1, 2)
    yaws = np.zeros(len(pts))
    if len(pts) > 1:
        d = np.diff(pts, axis=0)
        yaws[:-1] = np.arctan2(d[:, 1], d[:, 0])
        yaws[-1] = yaws[-2]
    poses = [pose_stamped_msg(kit, p[0], p[1], header, float(a))
             for p, a in zip(pts, yaws, strict=True)]
    return kit.Path(header=header, poses=poses)


def path_points(msg: Any) -> np.ndarray:
    """``nav_msgs/Path`` -> (K, 2) float64 (x, y) of its poses."""
    return np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses],
                    np.float64).reshape(-1, 2)


def compressed_png_msg(kit: MessageKit, png: bytes, header: Any) -> Any:
    """PNG bytes -> ``sensor_msgs/CompressedImage`` (format "png")."""
    return kit.CompressedImage(header=header, format="png", data=kit.u8(png))
