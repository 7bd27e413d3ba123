"""``imagine ros`` with real ROS 2 (rclpy from the ``[ros]`` extra, Fast DDS on loopback): a
publisher -> the node -> a subscriber, compared with ``planning.pipeline.plan`` on the same
input; bad messages are warnings and the node keeps going; the CLI runs the node too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from perception.io import kitti_image_size, nominal_kitti_calib
from perception.labels import raw_to_train
from perception.stereo.sgbm import SgbmConfig
from planning.pipeline import LidarInput, Models, StereoInput, UnknownMode
from service.models import load_models
from service.ros.frames import FrameResult, PlanSettings, plan_frame
from service.settings import ServiceSettings
from tests.service.conftest import WALL_X, stereo_pair, tiny_scan

ROOT = Path(__file__).resolve().parents[2]
DOMAIN_ID = 1 + (os.getpid() % 100)  # one DDS domain per test run (<= 101: clear of the
# ephemeral ports on Linux), so parallel runs do not meet
_ENV = {
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",  # DDS on loopback only
    "ROS_DOMAIN_ID": str(DOMAIN_ID),
}

rclpy = pytest.importorskip(
    "rclpy", reason="rclpy is not installed: pip install -e '.[ros]' (ROS 2 wheels from PyPI)")

with warnings.catch_warnings():  # lark (rosidl) warns on import under some versions
    warnings.simplefilter("ignore", DeprecationWarning)
    from geometry_msgs.msg import PoseStamped  # noqa: E402
    from nav_msgs.msg import OccupancyGrid  # noqa: E402
    from nav_msgs.msg import Path as PathMsg  # noqa: E402
    from rclpy.context import Context  # noqa: E402
    from rclpy.executors import SingleThreadedExecutor  # noqa: E402
    from rclpy.node import Node  # noqa: E402
    from rclpy.parameter import Parameter  # noqa: E402
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402

    from service.ros.messages import (  # noqa: E402
        arrays_to_cloud,
        calib_from_projections,
        camera_info_msg,
        cloud_to_arrays,
        header_msg,
        ids_to_image,
        occupancy_grid_values,
        path_points,
        pose_stamped_msg,
        rclpy_kit,
        rgb_to_image,
        stamp_ns,
    )
    from service.ros.node import ImagineNode  # noqa: E402

KIT = rclpy_kit()
OUTPUTS = {"imagine/observed_map": OccupancyGrid, "imagine/map": OccupancyGrid,
           "imagine/obstacle_probability": OccupancyGrid, "imagine/plan": PathMsg}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module", autouse=True)
def ros_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        for k, v in _ENV.items():
            mp.setenv(k, v)
        mp.setenv("ROS_LOG_DIR", str(tmp_path_factory.mktemp("ros_log")))
        yield


@pytest.fixture(scope="module")
def tiny_models(tiny_weights: Path) -> Models:
    return load_models(ServiceSettings(weights=tiny_weights, require_weights=True,
                                       segmenter=False))


def wait_for(pred: Callable[[], bool], timeout: float = 20.0,
             what: str | Callable[[], str] = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            text = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout} s waiting for {text}")
        time.sleep(0.01)


class Graph:
    """One rclpy context with the node under test and a peer node (publishers of the inputs,
    subscribers of the outputs), spun by one executor in a thread."""

    def __init__(self, models: Models, params: dict[str, Any], ns: str = "") -> None:
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        # Reliable sensor topics here: each input is published once and must arrive (the
        # default, best effort, is exercised by the CLI test, which streams).
        params = {"qos.sensor.reliability": "reliable", **params}
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        self.node = ImagineNode(models, context=self.ctx, parameter_overrides=overrides,
                                namespace=ns or None)
        self.peer = Node("peer", context=self.ctx, namespace=ns or None)
        self.got: dict[str, list[Any]] = {t: [] for t in OUTPUTS}
        self.lock = threading.Lock()
        self.subs = [self.peer.create_subscription(typ, topic, self._keep(topic), LATCHED)
                     for topic, typ in OUTPUTS.items()]
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _keep(self, topic: str) -> Callable[[Any], None]:
        def cb(msg: Any) -> None:
            with self.lock:
                self.got[topic].append(msg)
        return cb

    def publisher(self, typ: type, topic: str) -> Any:
        pub = self.peer.create_publisher(typ, topic, 5)
        wait_for(lambda: pub.get_subscription_count() > 0, what=f"the node to subscribe {topic}")
        return pub

    def wait_outputs(self, n: int, topics: tuple[str, ...] = tuple(OUTPUTS)) -> None:
        wait_for(lambda: all(len(self.got[t]) >= n for t in topics), 30.0,
                 lambda: f"{n} message(s) on each of {topics} (have "
                 f"{ {t: len(v) for t, v in self.got.items()} }; warnings "
                 f"{list(self.node.warnings)})")

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.peer.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.thread.join(timeout=10)


@pytest.fixture
def graph_factory() -> Iterator[Callable[..., Graph]]:
    made: list[Graph] = []

    def make(models: Models, params: dict[str, Any], ns: str = "") -> Graph:
        g = Graph(models, params, ns)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


def assert_outputs(g: Graph, i: int, stamp: int, want: FrameResult, frame: str) -> None:
    for topic, layer in zip(("imagine/observed_map", "imagine/map",
                             "imagine/obstacle_probability"),
                            (want.observed, want.completed, want.probability), strict=True):
        msg = g.got[topic][i]
        assert stamp_ns(msg.header) == stamp and msg.header.frame_id == frame
        assert (msg.info.width, msg.info.height, msg.info.resolution) == (256, 256,
                                                                           pytest.approx(0.2))
        assert (msg.info.origin.position.x, msg.info.origin.position.y) == (0.0, -25.6)
        np.testing.assert_array_equal(occupancy_grid_values(msg), layer)
    path = g.got["imagine/plan"][i]
    assert stamp_ns(path.header) == stamp and path.header.frame_id == frame
    assert want.path_xy is not None
    np.testing.assert_allclose(path_points(path), want.path_xy)
    assert all(stamp_ns(p.header) == stamp for p in path.poses)


def test_lidar_cloud_with_labels_and_goal_round_trip(graph_factory: Callable[..., Graph],
                                                     tiny_models: Models) -> None:
    g = graph_factory(tiny_models, {})  # defaults: lidar, label field, unknown=inpaint
    goal_pub = g.publisher(PoseStamped, "goal_pose")
    cloud_pub = g.publisher(PointCloud2, "points")
    goal_pub.publish(pose_stamped_msg(KIT, 30.0, 0.0, header_msg(KIT, 0, "velodyne")))
    wait_for(lambda: g.node.goal == (30.0, 0.0), what="the goal")
    pts, lab = tiny_scan()
    stamp = 1_700_000_000_123_456_789
    cloud = arrays_to_cloud(KIT, pts, lab, header_msg(KIT, stamp, "velodyne"))
    back = cloud_to_arrays(cloud)  # rclpy's message classes convert like rosbags' do
    np.testing.assert_array_equal(back[0], pts)
    cloud_pub.publish(cloud)
    g.wait_outputs(1)
    calib = nominal_kitti_calib()
    want = plan_frame(LidarInput(pts, raw_to_train(lab), None, None, calib,
                                 kitti_image_size(calib.focal)),
                      (30.0, 0.0), tiny_models, PlanSettings())
    assert_outputs(g, 0, stamp, want, "velodyne")
    completed = occupancy_grid_values(g.got["imagine/map"][0])
    assert np.any((completed > 0) & (completed < 100)), "imagined cells are costs 1..99"
    assert list(g.node.warnings) == []
    # A second frame with a new goal: planned again, stamped with its own stamp.
    goal_pub.publish(pose_stamped_msg(KIT, 40.0, -5.0, header_msg(KIT, 0, "")))
    wait_for(lambda: g.node.goal == (40.0, -5.0), what="the second goal")
    cloud_pub.publish(arrays_to_cloud(KIT, pts, lab, header_msg(KIT, stamp + 100_000_000,
                                                                "velodyne")))
    g.wait_outputs(2)
    path = path_points(g.got["imagine/plan"][1])
    np.testing.assert_allclose(path[-1], (40.1, -4.9))
    assert stamp_ns(g.got["imagine/map"][1].header) == stamp + 100_000_000


def test_stereo_pair_synchronised_with_camera_infos(graph_factory: Callable[..., Graph]) -> None:
    models = Models(stereo=SgbmConfig(), stereo_error=None)
    g = graph_factory(models, {"input": "stereo", "stereo_labels": True, "unknown": "free",
                                 "goal": "20,8", "frame_id": "base_scan",
                                 "label_ids": "raw"}, ns="/robot")
    left, right = stereo_pair()
    labels = np.full(left.shape[:2], 50, np.uint8)  # raw id 50: building
    size = (left.shape[1], left.shape[0])
    nominal = nominal_kitti_calib()
    p2, p3 = np.array(nominal.P2), np.array(nominal.P3)
    for p in (p2, p3):  # the principal point in the middle of this small image
        p[0, 2], p[1, 2] = size[0] / 2, size[1] / 2
    calib = calib_from_projections(p2, p3, nominal.Tr)
    pubs = {name: g.publisher(typ, topic) for name, typ, topic in (
        ("left", Image, "stereo/left/image_rect"), ("right", Image, "stereo/right/image_rect"),
        ("labels", Image, "stereo/left/labels"),
        ("left_info", CameraInfo, "stereo/left/camera_info"),
        ("right_info", CameraInfo, "stereo/right/camera_info"))}
    t_left = 42_000_000_000
    t_right = t_left + 3_000_000  # 3 ms apart: within the default 50 ms slop
    hl, hr = header_msg(KIT, t_left, "cam2"), header_msg(KIT, t_right, "cam3")
    pubs["right"].publish(rgb_to_image(KIT, right, hr, "bgr8"))
    pubs["right_info"].publish(camera_info_msg(KIT, calib.P3, size, hr))
    pubs["left_info"].publish(camera_info_msg(KIT, calib.P2, size, hl))
    pubs["labels"].publish(ids_to_image(KIT, labels, hl))
    pubs["left"].publish(rgb_to_image(KIT, left, hl))
    g.wait_outputs(1)
    want = plan_frame(StereoInput(left, right, raw_to_train(labels.astype(np.uint32)), calib),
                      (20.0, 8.0), models, PlanSettings(unknown=UnknownMode.FREE))
    assert np.count_nonzero(want.observed == 100) > 20, "the labelled plane is seen"
    assert_outputs(g, 0, t_left, want, "base_scan")
    assert g.got["imagine/map"][0].header.frame_id == "base_scan"


def test_bad_messages_are_warnings_and_the_node_keeps_going(
        graph_factory: Callable[..., Graph]) -> None:
    g = graph_factory(Models(), {"unknown": "free", "goal": "30,0"})
    cloud_pub = g.publisher(PointCloud2, "points")
    goal_pub = g.publisher(PoseStamped, "goal_pose")
    pts, lab = tiny_scan()

    def warned(text: str) -> Callable[[], bool]:
        return lambda: any(text in w for w in g.node.warnings)

    cloud_pub.publish(arrays_to_cloud(KIT, pts, None, header_msg(KIT, 1, "velodyne")))
    wait_for(warned("/points: PointCloud2 has no 'label' field (fields: x, y, z, intensity)"),
             what="the missing-label warning")
    bad = arrays_to_cloud(KIT, pts, lab, header_msg(KIT, 2, "velodyne"))
    bad.fields[0].datatype = 5  # x as INT32
    cloud_pub.publish(bad)
    wait_for(warned("/points: PointCloud2 field 'x' is int32, expected float32"),
             what="the wrong-type warning")
    goal_pub.publish(pose_stamped_msg(KIT, 80.0, 0.0, header_msg(KIT, 3, "velodyne")))
    wait_for(warned("/goal_pose: goal (80, 0) m lies outside the grid"),
             what="the goal warning")
    assert g.node.goal == (30.0, 0.0), "the previous goal is kept"
    goal_pub.publish(pose_stamped_msg(KIT, WALL_X + 0.1, 3.0, header_msg(KIT, 4, "velodyne")))
    wait_for(lambda: g.node.goal == (WALL_X + 0.1, 3.0), what="the goal in the wall")
    cloud_pub.publish(arrays_to_cloud(KIT, pts, lab, header_msg(KIT, 5, "velodyne")))
    g.wait_outputs(1)  # maps, and an empty Path: the goal lies in an observed obstacle
    assert g.got["imagine/plan"][0].poses == []
    wait_for(warned("lies in an observed obstacle (building); published the maps and an "
                    "empty Path"), what="the obstacle-goal warning")
    goal_pub.publish(pose_stamped_msg(KIT, 20.0, 0.0, header_msg(KIT, 6, "map")))
    wait_for(lambda: g.node.goal_frame == "map", what="the goal in another frame")
    cloud_pub.publish(arrays_to_cloud(KIT, pts, lab, header_msg(KIT, 7, "velodyne")))
    wait_for(warned("the goal is in frame 'map', the grid in 'velodyne'"),
             what="the frame warning")
    goal_pub.publish(pose_stamped_msg(KIT, 30.0, 0.0, header_msg(KIT, 8, "velodyne")))
    wait_for(lambda: g.node.goal_frame == "velodyne", what="a good goal")
    cloud_pub.publish(arrays_to_cloud(KIT, pts, lab, header_msg(KIT, 9, "velodyne")))
    g.wait_outputs(2, ("imagine/plan",))
    assert len(g.got["imagine/plan"][-1].poses) == 151  # 30 m straight ahead, 0.2 m cells
    assert stamp_ns(g.got["imagine/plan"][-1].header) == 9


def test_bad_parameters_are_clear_errors() -> None:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    try:
        for params, match in (
            ({"unknown": "maybe"}, "parameter unknown must be one of inpaint, free, occupied"),
            ({"unknown": "free", "goal": "99,0"}, r"parameter goal: goal \(99, 0\) m lies "
                                                  "outside the grid"),
            ({}, "unknown=inpaint needs the inpainting model"),
            ({"unknown": "free", "velo_to_camera": [1.0, 2.0]},
             "parameter velo_to_camera must be 12 numbers"),
            ({"unknown": "free", "sync.slop": -1.0}, "sync.slop must be a finite number >= 0"),
        ):
            with pytest.raises(ValueError, match=match):
                ImagineNode(Models(), context=ctx,
                            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        # Integers where a float is meant are fine.
        node = ImagineNode(Models(), context=ctx, parameter_overrides=[
            Parameter("unknown", value="free"), Parameter("imagined_cost", value=3)])
        assert node.settings.trust.lam == 3.0
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_imagine_ros_command_runs_the_node(tiny_weights: Path, tmp_path: Path) -> None:
    """The CLI entry point: a subprocess node in a namespace, parameters from --ros-args."""
    env = {**os.environ, **_ENV, "ROS_LOG_DIR": str(tmp_path)}
    cmd = [sys.executable, "-m", "service.cli", "ros", "--weights", str(tiny_weights),
           "--no-segmenter", "--ros-args", "-p", "unknown:=free", "-p", "goal:='30,0'",
           "-r", "__ns:=/cli_test"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    got: list[Any] = []
    try:
        peer = Node("cli_peer", context=ctx, namespace="/cli_test")
        peer.create_subscription(OccupancyGrid, "imagine/map", got.append, LATCHED)
        paths: list[Any] = []
        peer.create_subscription(PathMsg, "imagine/plan", paths.append, LATCHED)
        pub = peer.create_publisher(PointCloud2, "points", 5)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(peer)
        deadline = time.monotonic() + 90
        while pub.get_subscription_count() == 0:
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "the node never subscribed"
            executor.spin_once(timeout_sec=0.1)
        pts, lab = tiny_scan()
        cloud = arrays_to_cloud(KIT, pts, lab, header_msg(KIT, 77_000_000_001, "velodyne"))
        sent = 0.0
        while not (got and paths):
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "no output from the node"
            if time.monotonic() - sent > 1.0:
                # The default sensor QoS is best effort, as a lidar driver's: a cloud can be
                # lost (the first one right after discovery, or under load), so it streams.
                pub.publish(cloud)
                sent = time.monotonic()
            executor.spin_once(timeout_sec=0.1)
        assert stamp_ns(got[0].header) == 77_000_000_001
        assert len(paths[0].poses) == 151
        executor.shutdown()
        peer.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            out = proc.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out = proc.communicate()[0]
    assert proc.returncode == 0, out
    assert "planning on lidar" in out


def test_imagine_ros_with_a_bad_parameter_exits_with_one_line(
        tiny_weights: Path, capsys: pytest.CaptureFixture) -> None:
    from service.cli import main

    for ros_args, match in ((["-p", "unknown:=maybe"],
                             "parameter unknown must be one of inpaint, free, occupied"),
                            (["-p", "sync.queue_size:=abc"],
                             "Trying to set parameter 'sync.queue_size' to 'abc'")):
        rc = main(["ros", "--weights", str(tiny_weights), "--no-segmenter", "--ros-args",
                   *ros_args])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert rc == 2
        assert err.startswith("imagine ros: error: ") and match in err
