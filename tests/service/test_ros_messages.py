"""service.ros without a ROS graph: message conversion (rosbags' classes), the stamp matcher,
frame decoding and the published layers, and that ``imagine --help`` stays light."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from perception.grid import DEFAULT_GRID
from perception.io import kitti_image_size, nominal_kitti_calib
from perception.labels import raw_to_train
from planning.pipeline import LidarInput, Models, PlanQuery, UnknownMode, plan
from service.ros.frames import (
    DecodeConfig,
    Frame,
    FrameAssembler,
    FrameError,
    LabelIds,
    PlanSettings,
    decode_frame,
    grid_layers,
    ids_to_train,
    plan_frame,
)
from service.ros.sync import StampMatcher
from service.schemas import occupancy_values
from tests.service.conftest import WALL_X, WALL_Y, tiny_scan

rosbags = pytest.importorskip("rosbags", reason="rosbags is not installed (pip install -e '.[bag]')")

from service.ros.messages import (  # noqa: E402
    arrays_to_cloud,
    calib_from_projections,
    camera_info_msg,
    camera_info_projection,
    cloud_to_arrays,
    header_msg,
    ids_to_image,
    image_to_ids,
    image_to_rgb,
    occupancy_grid_msg,
    occupancy_grid_values,
    path_msg,
    path_points,
    rgb_to_image,
    rosbags_kit,
    stamp_ns,
)

ROOT = Path(__file__).resolve().parents[2]
KIT = rosbags_kit()


def _header(ns: int = 1_500_000_007, frame: str = "velodyne") -> object:
    return header_msg(KIT, ns, frame)


# -- PointCloud2 -----------------------------------------------------------------------------
def test_cloud_round_trip_keeps_points_labels_and_stamp() -> None:
    pts, lab = tiny_scan()
    msg = arrays_to_cloud(KIT, pts, lab, _header())
    assert stamp_ns(msg.header) == 1_500_000_007
    back, labels, dropped = cloud_to_arrays(msg)
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(labels, lab)
    assert dropped == 0
    # Without the label field asked for, no labels.
    assert cloud_to_arrays(msg, label_field=None)[1] is None
    assert cloud_to_arrays(msg, label_field="other")[1] is None


def _cloud(fields: list[tuple[str, int, str]], rows: np.ndarray, *, big: bool = False,
           height: int = 1, pad: int = 0) -> SimpleNamespace:
    """A hand-made PointCloud2 (any binding reads like this): fields (name, offset, code)."""
    from service.ros.messages import POINTFIELD_DTYPES

    code_to_dt = {v: k for k, v in POINTFIELD_DTYPES.items()}
    order = ">" if big else "<"
    step = max(off + np.dtype(code).itemsize for _, off, code in fields)
    n = len(rows)
    width = n // height
    buf = bytearray((width * step + pad) * height)
    for i, row in enumerate(rows):
        r, c = divmod(i, width)
        base = r * (width * step + pad) + c * step
        for (_, off, code), v in zip(fields, row, strict=True):
            b = np.array([v], np.dtype(code).newbyteorder(order)).tobytes()
            buf[base + off: base + off + len(b)] = b
    pf = [SimpleNamespace(name=name, offset=off, datatype=code_to_dt[code], count=1)
          for name, off, code in fields]
    return SimpleNamespace(header=_header(), height=height, width=width, fields=pf,
                           is_bigendian=big, point_step=step, row_step=width * step + pad,
                           data=bytes(buf), is_dense=False)


def test_cloud_big_endian_float64_row_padding_and_nan_points() -> None:
    rows = np.array([[1.0, 2.0, 3.0, 40], [np.nan, 0.0, 0.0, 50], [4.0, 5.0, 6.0, 44],
                     [7.0, -8.0, 9.5, 70]])
    fields = [("x", 0, "f8"), ("y", 8, "f8"), ("z", 16, "f8"), ("label", 24, "u2")]
    msg = _cloud(fields, rows, big=True, height=2, pad=3)
    pts, labels, dropped = cloud_to_arrays(msg)
    assert dropped == 1
    np.testing.assert_allclose(pts[:, :3], rows[[0, 2, 3], :3])
    np.testing.assert_array_equal(pts[:, 3], 0.0)  # no intensity field
    np.testing.assert_array_equal(labels, [40, 44, 70])


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ([("x", 0, "f4"), ("y", 4, "f4")], r"lacks field\(s\) z .*has: x, y"),
        ([("x", 0, "i4"), ("y", 4, "f4"), ("z", 8, "f4")], r"'x' is int32, expected float"),
        ([("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4"), ("label", 12, "i2")],
         "label field 'label' holds negative values"),
    ],
)
def test_cloud_with_wrong_fields_is_a_clear_error(fields: list, match: str) -> None:
    rows = np.array([[1.0] * (len(fields) - 1) + [-3.0]])
    with pytest.raises(ValueError, match=match):
        cloud_to_arrays(_cloud(fields, rows))


def test_cloud_with_too_little_data_is_a_clear_error() -> None:
    msg = arrays_to_cloud(KIT, np.ones((4, 4)), None, _header())
    msg.data = msg.data[:-8]
    with pytest.raises(ValueError, match="PointCloud2 data has 56 bytes"):
        cloud_to_arrays(msg)


# -- images and calibration ------------------------------------------------------------------
def test_images_in_every_supported_encoding() -> None:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8"):
        np.testing.assert_array_equal(image_to_rgb(rgb_to_image(KIT, rgb, _header(), enc)), rgb)
    # Row padding (step > width * 3) is skipped.
    padded = np.zeros((5, 7 * 3 + 5), np.uint8)
    padded[:, :21] = rgb.reshape(5, 21)
    msg = SimpleNamespace(height=5, width=7, encoding="rgb8", is_bigendian=0, step=26,
                          data=padded.tobytes())
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)
    ids = rng.integers(0, 300, (4, 6))
    np.testing.assert_array_equal(image_to_ids(ids_to_image(KIT, ids, _header(), "mono16")), ids)
    with pytest.raises(ValueError, match="colour image encoding 'yuv422' is not supported"):
        image_to_rgb(SimpleNamespace(height=1, width=1, encoding="yuv422", is_bigendian=0,
                                     step=2, data=b"\0\0"))
    with pytest.raises(ValueError, match="labels image encoding 'rgb8' is not supported"):
        image_to_ids(rgb_to_image(KIT, rgb, _header()))


def test_camera_info_gives_the_kitti_calibration_back() -> None:
    nominal = nominal_kitti_calib()
    size = kitti_image_size(nominal.focal)
    left = camera_info_msg(KIT, nominal.P2, size, _header())
    right = camera_info_msg(KIT, nominal.P3, size, _header())
    p2, got_size = camera_info_projection(left)
    assert got_size == size
    calib = calib_from_projections(p2, camera_info_projection(right)[0], nominal.Tr)
    assert calib.baseline == pytest.approx(nominal.baseline)
    np.testing.assert_allclose(calib.P2, nominal.P2)
    np.testing.assert_allclose(calib.Tr, nominal.Tr)
    uncalibrated = camera_info_msg(KIT, np.zeros((3, 4)), size, _header())
    with pytest.raises(ValueError, match="not calibrated"):
        camera_info_projection(uncalibrated)


# -- the stamp matcher -----------------------------------------------------------------------
def test_exact_matcher_pairs_equal_stamps_only() -> None:
    m = StampMatcher(["left", "right"], slop_ns=0)
    assert m.push("left", 100, "L1") == []
    assert m.push("right", 101, "R~") == []
    assert m.push("right", 100, "R1") == [{"left": "L1", "right": "R1"}]
    # The pair is consumed, and anything older; R~ (newer, arrived first) waits on.
    assert m.pending() == {"left": 0, "right": 1}
    assert m.push("left", 200, "L2") == []
    assert m.push("right", 200, "R2") == [{"left": "L2", "right": "R2"}]


def test_approximate_matcher_takes_the_nearest_within_slop_and_drops_older() -> None:
    m = StampMatcher(["a", "b", "c"], slop_ns=10, queue_size=3)
    m.push("a", 100, "a100")
    m.push("a", 120, "a120")
    m.push("b", 118, "b118")
    assert m.push("c", 150, "c150") == []  # nothing within 10 ns of 150
    assert m.push("c", 123, "c123") == [{"a": "a120", "b": "b118", "c": "c123"}]
    assert m.pending() == {"a": 0, "b": 0, "c": 1}  # a100 was older than the match: dropped
    for t in range(5):
        m.push("a", 1000 + t, t)
    assert m.pending()["a"] == 3  # bounded queue
    with pytest.raises(KeyError, match="unknown key 'd'"):
        m.push("d", 1, None)


def test_frame_assembler_matches_stereo_with_camera_infos() -> None:
    cfg = DecodeConfig(input="stereo", stereo_labels=True)
    asm = FrameAssembler(cfg, slop_ns=5_000_000)
    nominal = nominal_kitti_calib()
    h = _header(10_000_000_000)
    h2 = _header(10_002_000_000)  # 2 ms later: within the slop
    assert asm.push("left", SimpleNamespace(header=h)) == []
    assert asm.push("right", SimpleNamespace(header=h2)) == []
    assert asm.push("labels", SimpleNamespace(header=h)) == []
    assert asm.push("left_info", camera_info_msg(KIT, nominal.P2, (8, 8), h)) == []
    frames = asm.push("right_info", camera_info_msg(KIT, nominal.P3, (8, 8), h2))
    assert len(frames) == 1
    assert frames[0].stamp_ns == 10_000_000_000 and frames[0].frame_id == "velodyne"
    assert set(frames[0].msgs) == {"left", "right", "labels", "left_info", "right_info"}
    # Latest camera info instead of matched ones.
    latest = FrameAssembler(DecodeConfig(input="stereo", sync_camera_info=False))
    latest.push("left_info", "Li")
    latest.push("right_info", "Ri")
    latest.push("left", SimpleNamespace(header=h))
    (frame,) = latest.push("right", SimpleNamespace(header=h))
    assert frame.msgs["left_info"] == "Li" and frame.msgs["right_info"] == "Ri"


# -- decoding and layers ---------------------------------------------------------------------
def test_label_ids_raw_train_and_auto() -> None:
    raw = np.array([40, 50, 10, 252 | (7 << 16), 0])
    np.testing.assert_array_equal(ids_to_train(raw, LabelIds.RAW, "x"), raw_to_train(raw))
    notes: list[str] = []
    train = np.array([9, 12, 14, 9, 0])  # mostly ids that are no raw id
    np.testing.assert_array_equal(ids_to_train(train, LabelIds.AUTO, "labels", notes), train)
    assert "learning ids" in notes[0]
    with pytest.raises(ValueError, match="values up to 252, not train ids 0..19"):
        ids_to_train(raw, LabelIds.TRAIN, "labels")


def test_decode_frame_names_the_problem_and_the_role() -> None:
    pts, lab = tiny_scan()
    unlabelled = arrays_to_cloud(KIT, pts, None, _header())
    frame = Frame(1, "velodyne", {"cloud": unlabelled})
    with pytest.raises(FrameError, match="PointCloud2 has no 'label' field") as info:
        decode_frame(frame, DecodeConfig())
    assert info.value.role == "cloud"
    frame = Frame(1, "velodyne", {"cloud": arrays_to_cloud(KIT, pts, lab, _header())})
    with pytest.raises(FrameError, match="no CameraInfo received yet") as info:
        decode_frame(frame, DecodeConfig(lidar_labels="image"))
    assert info.value.role == "left_info"
    with pytest.raises(ValueError, match="velo_to_camera: its 3 x 3 part is not a rotation"):
        DecodeConfig(velo_to_camera=np.ones(12))
    with pytest.raises(ValueError, match="'nope' is not a valid InputKind"):
        DecodeConfig(input="nope")


def test_layers_are_the_plan_in_ros_order() -> None:
    pts, lab = tiny_scan()
    msg = arrays_to_cloud(KIT, pts, lab, _header())
    inp = decode_frame(Frame(1, "velodyne", {"cloud": msg}), DecodeConfig())
    assert isinstance(inp, LidarInput)
    result = plan_frame(inp, (30.0, 0.0), Models(), PlanSettings(unknown=UnknownMode.FREE))
    # The same input built by hand, planned by the library directly.
    calib = nominal_kitti_calib()
    direct = plan(LidarInput(pts, raw_to_train(lab), None, None, calib,
                             kitti_image_size(calib.focal)),
                  PlanQuery(goal=(30.0, 0.0), unknown=UnknownMode.FREE), Models())
    np.testing.assert_array_equal(result.completed, occupancy_values(direct)[::-1])
    assert direct.path is not None and result.path_xy is not None
    assert len(result.path_xy) == len(direct.path)
    np.testing.assert_allclose(result.path_xy[-1], (30.1, 0.1))
    # ROS order: the wall at x = 25 m, y in [1, 6) m is row floor((y + 25.6) / 0.2).
    g = DEFAULT_GRID
    col = int((WALL_X - g.x_min) / g.resolution)
    for y in (WALL_Y[0] + 0.1, WALL_Y[1] - 0.1):
        row = int(np.floor((y - g.y_min) / g.resolution))
        assert result.observed[row, col] == 100
        assert result.completed[row, col] == 100
        assert result.probability[row, col] == 100
    assert result.observed[128, 50] == 0  # road ahead at y = 0
    assert result.observed[0, 0] == -1  # never seen
    # The message carries the values and the ROS origin.
    grid_msg = occupancy_grid_msg(KIT, result.observed, g, _header())
    assert (grid_msg.info.width, grid_msg.info.height) == (256, 256)
    assert (grid_msg.info.origin.position.x, grid_msg.info.origin.position.y) == (0.0, -25.6)
    np.testing.assert_array_equal(occupancy_grid_values(grid_msg), result.observed)
    path = path_msg(KIT, result.path_xy, _header())
    np.testing.assert_allclose(path_points(path), result.path_xy)
    assert path.poses[0].pose.orientation.w == pytest.approx(1.0)  # facing +x along the road
    observed, completed, prob = grid_layers(result.outcome)
    np.testing.assert_array_equal(completed, result.completed)


def test_plan_frame_without_goal_or_with_a_refused_goal_still_gives_maps() -> None:
    pts, lab = tiny_scan()
    inp = decode_frame(Frame(1, "velodyne", {"cloud": arrays_to_cloud(KIT, pts, lab, _header())}),
                       DecodeConfig())
    settings = PlanSettings(unknown=UnknownMode.FREE)
    no_goal = plan_frame(inp, None, Models(), settings)
    assert no_goal.path_xy is None and not no_goal.has_goal
    wall = plan_frame(inp, (WALL_X + 0.1, 3.0), Models(), settings)
    assert wall.has_goal and wall.path_xy is None
    assert "lies in an observed obstacle (building)" in (wall.goal_error or "")
    outside = plan_frame(inp, (80.0, 0.0), Models(), settings)
    assert "lies outside the grid" in (outside.goal_error or "")
    np.testing.assert_array_equal(no_goal.observed, wall.observed)


# -- the CLI stays light ---------------------------------------------------------------------
_PROBE = """
import contextlib, io, json, sys
from service.cli import build_parser
parser = build_parser()
with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):
    parser.parse_args(["--help"])
heavy = [m for m in ("torch", "open3d", "numba", "rclpy", "rosbags") if m in sys.modules]
print(json.dumps({"heavy": heavy, "help": out.getvalue()}))
"""


def test_help_lists_ros_and_bag_without_importing_them() -> None:
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=True)
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["heavy"] == []
    assert "ros " in doc["help"] and "bag " in doc["help"]


def test_imagine_ros_without_rclpy_says_how_to_get_it() -> None:
    code = ("import sys\nsys.modules['rclpy'] = None\nfrom service.cli import main\n"
            "sys.exit(main(['ros', '--no-segmenter']))\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "imagine ros: error: rclpy is not installed")
    assert "pip install 'planning-by-imagining[ros]'" in proc.stderr
