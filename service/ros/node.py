"""``imagine ros``: an rclpy node that plans on every sensor frame (needs the ``[ros]`` extra).

Subscribes (topic names, QoS and everything else are ROS parameters, ``PARAMETERS``):

* lidar (``input: lidar``): ``sensor_msgs/PointCloud2`` on ``topics.cloud`` with a per-point
  label field (``lidar_labels: field``; SemanticKITTI raw ids or train ids, ``label_ids``), or
  without labels plus the left camera: a per-pixel labels ``Image`` (``lidar_labels: image``)
  or the colour ``Image`` for the segmentation model (``segment``), with its ``CameraInfo``;
* stereo (``input: stereo``): a rectified colour pair (``Image`` x 2 + ``CameraInfo`` x 2),
  matched by stamp (``sync.slop`` seconds; 0 = exact), optionally with a labels ``Image``;
* a goal, ``geometry_msgs/PoseStamped`` on ``topics.goal`` in the grid's frame (metres,
  velodyne convention x forward, y left); ``goal`` gives one at start.

Publishes, with the header stamp of the input frame (the cloud's, or the left image's):
``nav_msgs/OccupancyGrid`` x 3 (observed map, completed map, obstacle probability 0..100; see
``service.ros.frames.FrameResult``), ``nav_msgs/Path`` (the A* path, poses at cell centres
facing along the path) and, when ``topics.panel`` is set, the PNG panel as
``sensor_msgs/CompressedImage``. Every frame goes through ``planning.pipeline.plan``.

Calibration: P of the left / right ``CameraInfo`` (K and the baseline from the right P) and
``velo_to_camera`` (3 x 4 row-major, velodyne -> the rectified frame the left P projects from;
default the nominal KITTI mount). Lidar with a label field uses the nominal KITTI camera for
the camera-view filter.

Frames are planned on a worker thread, newest first: a frame that arrives while one is being
planned replaces any frame still waiting (``dropped_frames`` counts them), so the maps stay
current when planning is slower than the sensor. A bad message or goal is a logged warning
naming the topic and the problem (the same text at most every 5 s); the node keeps running.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from perception.errors import InputError, ModelUnavailable
from perception.grid import DEFAULT_GRID, GridSpec
from planning.belief import DEFAULT_TRUST, Footprint, TrustConfig
from planning.pipeline import Models, Timer, UnknownMode
from service.ros.frames import (
    NOMINAL_VELO_TO_CAMERA,
    DecodeConfig,
    Frame,
    FrameAssembler,
    FrameError,
    FrameResult,
    PlanSettings,
    decode_frame,
    goal_problem,
    plan_frame,
)
from service.ros.messages import (
    MessageKit,
    compressed_png_msg,
    header_msg,
    occupancy_grid_msg,
    path_msg,
    rclpy_kit,
)

__all__ = ["ImagineNode", "PARAMETERS", "Param", "spin"]


@dataclass(frozen=True)
class Param:
    """One ROS parameter: its name, default and meaning (the README table is made from these)."""

    name: str
    default: Any
    doc: str
    choices: tuple[str, ...] = ()


PARAMETERS: tuple[Param, ...] = (
    Param("input", "lidar", "which sensor is planned on", ("lidar", "stereo")),
    Param("lidar_labels", "field", "where lidar points get classes: the cloud's label field, a "
          "labels Image, or the segmenter on the colour Image", ("field", "image", "segment")),
    Param("label_field", "label", "PointCloud2 field with per-point labels (any integer type)"),
    Param("label_ids", "auto", "label values are SemanticKITTI raw ids, train ids 0..19, or "
          "guessed", ("auto", "raw", "train")),
    Param("stereo_labels", False, "stereo: a labels Image of the left view is synchronised too "
          "(false: the segmentation model labels the left image)"),
    Param("velo_to_camera", [float(v) for v in NOMINAL_VELO_TO_CAMERA.reshape(-1)],
          "velodyne -> rectified camera frame of the left P, 3 x 4 row-major (nominal KITTI)"),
    Param("sync.slop", 0.05, "largest stamp difference of synchronised messages, s (0 = exact)"),
    Param("sync.queue_size", 10, "messages kept per synchronised topic"),
    Param("sync.camera_info", True, "match CameraInfo by stamp too (false: use the latest)"),
    Param("unknown", "inpaint", "how unknown cells are planned", ("inpaint", "free", "occupied")),
    Param("imagined_cost", DEFAULT_TRUST.lam, "lambda of an imagined cell's cost "
          "1 + lambda * -log(1 - p)"),
    Param("robot_radius", 0.0, "robot radius, m (Nav2 inflation semantics)"),
    Param("inflation_radius", 0.0, "inflation radius, m"),
    Param("corner_cutting", True, "A* may cut corners diagonally"),
    Param("goal", "", "initial goal 'x,y' in metres (grid frame); '' = wait for topics.goal"),
    Param("frame_id", "", "frame of the published grids and path ('' = the input's frame id; "
          "'velodyne' when that is empty)"),
    Param("topics.cloud", "points", "PointCloud2 input"),
    Param("topics.left_image", "stereo/left/image_rect", "left rectified colour Image"),
    Param("topics.right_image", "stereo/right/image_rect", "right rectified colour Image"),
    Param("topics.left_info", "stereo/left/camera_info", "left CameraInfo"),
    Param("topics.right_info", "stereo/right/camera_info", "right CameraInfo"),
    Param("topics.labels", "stereo/left/labels", "per-pixel class ids of the left view "
          "(mono8 / mono16 Image)"),
    Param("topics.goal", "goal_pose", "PoseStamped goal"),
    Param("topics.observed", "imagine/observed_map", "OccupancyGrid: the observed map"),
    Param("topics.map", "imagine/map", "OccupancyGrid: the completed map the path was planned on"),
    Param("topics.probability", "imagine/obstacle_probability", "OccupancyGrid: obstacle "
          "probability 0..100"),
    Param("topics.path", "imagine/plan", "Path"),
    Param("topics.panel", "", "CompressedImage PNG panel ('' = not published)"),
    Param("qos.sensor.reliability", "best_effort", "sensor subscriptions",
          ("best_effort", "reliable")),
    Param("qos.sensor.depth", 5, "sensor subscription queue depth"),
    Param("qos.goal.reliability", "reliable", "goal subscription", ("best_effort", "reliable")),
    Param("qos.output.reliability", "reliable", "publishers", ("best_effort", "reliable")),
    Param("qos.output.durability", "transient_local", "publishers (transient_local: late "
          "subscribers get the last map)", ("transient_local", "volatile")),
    Param("qos.output.depth", 1, "publisher queue depth"),
)
_WARN_EVERY_S = 5.0
_ROLE_TOPIC = {"cloud": "topics.cloud", "left": "topics.left_image",
               "right": "topics.right_image", "left_info": "topics.left_info",
               "right_info": "topics.right_info", "labels": "topics.labels"}  # fmt: skip


def _qos(reliability: str, depth: int, durability: str = "volatile") -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
        reliability=(ReliabilityPolicy.RELIABLE if reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )  # fmt: skip


def _parse_goal(text: str) -> tuple[float, float] | None:
    text = text.strip()
    if not text:
        return None
    parts = text.replace(" ", "").split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"parameter goal: expected 'x,y' in metres, got {text!r}") from None
    return x, y


def _checked(spec: Param, value: Any) -> Any:
    """A declared parameter's value, converted to the default's type or a ValueError."""
    name, default = spec.name, spec.default
    if isinstance(default, list):
        if not isinstance(value, list | tuple | np.ndarray) or len(value) != len(default) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise ValueError(f"parameter {name} must be {len(default)} numbers, got {value!r}")
        return [float(v) for v in value]
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"parameter {name} must be a number, got {value!r}")
        value = float(value)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"parameter {name} must be a finite number >= 0, got {value}")
        return value
    if isinstance(default, int) and not isinstance(default, bool) and value < 1:
        raise ValueError(f"parameter {name} must be >= 1, got {value}")
    if spec.choices and value not in spec.choices:
        raise ValueError(f"parameter {name} must be one of {', '.join(spec.choices)}, "
                         f"got {value!r}")
    return value


class ImagineNode(Node):
    """The planning node (module docstring). ``models``: what ``service.models.load_models``
    loaded; ``threaded=False`` plans in the subscription callback instead of a worker."""

    def __init__(self, models: Models, *, node_name: str = "imagine",
                 grid: GridSpec = DEFAULT_GRID, threaded: bool = True, **node_kwargs: Any) -> None:
        # Set before anything can fail: rclpy destroys a half-made node at shutdown.
        self._cond = threading.Condition()
        self._stop = False
        self._worker: threading.Thread | None = None
        super().__init__(node_name, **node_kwargs)
        self.models = models
        self.kit: MessageKit = rclpy_kit()
        p = self._declare_all()
        self.decode_cfg = DecodeConfig(
            input=p["input"], lidar_labels=p["lidar_labels"], label_field=p["label_field"],
            ids=p["label_ids"], stereo_labels=p["stereo_labels"],
            velo_to_camera=np.asarray(p["velo_to_camera"], np.float64),
            sync_camera_info=p["sync.camera_info"],
        )  # fmt: skip
        self.settings = PlanSettings(
            unknown=UnknownMode(p["unknown"]),
            trust=TrustConfig(lam=p["imagined_cost"], kind=DEFAULT_TRUST.kind),
            footprint=Footprint(robot_radius_m=p["robot_radius"],
                                inflation_radius_m=max(p["robot_radius"], p["inflation_radius"])),
            corner_cutting=p["corner_cutting"], grid=grid,
        )  # fmt: skip
        if self.settings.unknown is UnknownMode.INPAINT and models.inpainter is None:
            raise ValueError(f"unknown=inpaint needs the inpainting model, which is not loaded "
                             f"({models.inpainter_error}); set -p unknown:=free or give weights")
        needs_segmenter = (
            (self.decode_cfg.input == "lidar" and self.decode_cfg.lidar_labels == "segment")
            or (self.decode_cfg.input == "stereo" and not self.decode_cfg.stereo_labels))
        if self.decode_cfg.input == "stereo" and models.stereo is None:
            raise ValueError(f"input=stereo needs stereo matching, which is not available "
                             f"({models.stereo_error})")
        if needs_segmenter and models.segmenter is None:
            raise ValueError(f"this input labels images with the segmentation model, which is "
                             f"not loaded ({models.segmenter_error}); send labels instead")
        self.frame_id: str = p["frame_id"]
        self.params = p
        self.goal: tuple[float, float] | None = None
        self.goal_frame = ""
        initial = _parse_goal(p["goal"])
        if initial is not None:
            problem = goal_problem(grid, initial)
            if problem:
                raise ValueError(f"parameter goal: {problem}")
            self.goal = initial
        self.assembler = FrameAssembler(self.decode_cfg, int(round(p["sync.slop"] * 1e9)),
                                        p["sync.queue_size"])
        self.warnings: deque[str] = deque(maxlen=100)
        self._warned_at: dict[str, float] = {}
        self.processed = 0
        self.dropped_frames = 0
        self.last_result: FrameResult | None = None
        self.last_timings: dict[str, float] = {}
        self._lock = threading.Lock()
        self._pending: Frame | None = None

        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid, Path
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2

        sensor_qos = _qos(p["qos.sensor.reliability"], p["qos.sensor.depth"])
        types = {"cloud": PointCloud2, "left": Image, "right": Image, "labels": Image,
                 "left_info": CameraInfo, "right_info": CameraInfo}  # fmt: skip
        self._subs = []
        for role in self.decode_cfg.roles():
            topic = p[_ROLE_TOPIC[role]]
            self._subs.append(self.create_subscription(
                types[role], topic, lambda msg, role=role: self._on_message(role, msg),
                sensor_qos))
        self._subs.append(self.create_subscription(
            PoseStamped, p["topics.goal"], self._on_goal, _qos(p["qos.goal.reliability"], 1)))
        out_qos = _qos(p["qos.output.reliability"], p["qos.output.depth"],
                       p["qos.output.durability"])
        self.pub_observed = self.create_publisher(OccupancyGrid, p["topics.observed"], out_qos)
        self.pub_map = self.create_publisher(OccupancyGrid, p["topics.map"], out_qos)
        self.pub_prob = self.create_publisher(OccupancyGrid, p["topics.probability"], out_qos)
        self.pub_path = self.create_publisher(Path, p["topics.path"], out_qos)
        self.pub_panel = (self.create_publisher(CompressedImage, p["topics.panel"], out_qos)
                          if p["topics.panel"] else None)
        if threaded:
            self._worker = threading.Thread(target=self._work, name="imagine-plan", daemon=True)
            self._worker.start()
        roles = ", ".join(f"{r} <- {self.resolve_topic_name(p[_ROLE_TOPIC[r]])}"
                          for r in self.decode_cfg.roles())
        self.get_logger().info(
            f"planning on {self.decode_cfg.input} ({roles}); unknown={self.settings.unknown}; "
            f"goal {self.goal if self.goal else 'from ' + self.resolve_topic_name(p['topics.goal'])}"
        )

    # -- parameters --------------------------------------------------------------------------
    def _declare_all(self) -> dict[str, Any]:
        """Declare every ``PARAMETERS`` entry and return the values, checked (ValueError naming
        the parameter). Numbers are typed loosely: 2 is accepted where 2.0 is meant."""
        from rcl_interfaces.msg import ParameterDescriptor

        values: dict[str, Any] = {}
        for spec in PARAMETERS:
            doc = spec.doc + (f" ({' | '.join(spec.choices)})" if spec.choices else "")
            loose = isinstance(spec.default, float | list)
            param = self.declare_parameter(
                spec.name, spec.default,
                ParameterDescriptor(description=doc, dynamic_typing=loose))
            values[spec.name] = _checked(spec, param.value)
        return values

    # -- callbacks ---------------------------------------------------------------------------
    def warn(self, text: str) -> None:
        """Log a warning (the same text at most every 5 s) and keep it in ``warnings``."""
        self.warnings.append(text)
        now = time.monotonic()
        if now - self._warned_at.get(text, -math.inf) >= _WARN_EVERY_S:
            self._warned_at[text] = now
            self.get_logger().warning(text)

    def _topic(self, role: str) -> str:
        key = _ROLE_TOPIC.get(role)
        return self.resolve_topic_name(self.params[key]) if key else role

    def _on_goal(self, msg: Any) -> None:
        x, y = float(msg.pose.position.x), float(msg.pose.position.y)
        topic = self.resolve_topic_name(self.params["topics.goal"])
        problem = goal_problem(self.settings.grid, (x, y))
        if problem:
            self.warn(f"{topic}: {problem}; goal ignored (the previous one is kept)")
            return
        with self._lock:
            self.goal = (x, y)
            self.goal_frame = str(msg.header.frame_id)

    def _on_message(self, role: str, msg: Any) -> None:
        try:
            with self._lock:
                frames = self.assembler.push(role, msg)
        except Exception as exc:  # a malformed header: never take the node down
            self.warn(f"{self._topic(role)}: message not usable ({exc})")
            return
        for frame in frames:
            if self._worker is None:
                self.process(frame)
                continue
            with self._cond:
                if self._pending is not None:
                    self.dropped_frames += 1
                self._pending = frame
                self._cond.notify()

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                frame, self._pending = self._pending, None
            if frame is not None:
                self.process(frame)

    # -- planning ----------------------------------------------------------------------------
    def process(self, frame: Frame) -> FrameResult | None:
        """Decode, plan and publish one frame; a problem is a warning and returns None."""
        with self._lock:
            goal, goal_frame = self.goal, self.goal_frame
        frame_id = self.frame_id or frame.frame_id or "velodyne"
        if goal is not None and goal_frame and goal_frame != frame_id:
            self.warn(f"{self.resolve_topic_name(self.params['topics.goal'])}: the goal is in "
                      f"frame '{goal_frame}', the grid in '{frame_id}' (this node does no tf "
                      "lookup): publish goals in the grid's frame; maps only until then")
            goal = None
        notes: list[str] = []
        timer = Timer()
        t0 = time.perf_counter()
        try:
            with timer("decode"):
                inp = decode_frame(frame, self.decode_cfg, notes)
            result = plan_frame(inp, goal, self.models, self.settings, notes, timer)
        except FrameError as exc:
            self.warn(f"{self._topic(exc.role)}: {exc.reason}; frame at "
                      f"{frame.stamp_ns / 1e9:.3f} s dropped")
            return None
        except (InputError, ModelUnavailable) as exc:
            self.warn(f"{exc.field}: {exc.reason}; frame at {frame.stamp_ns / 1e9:.3f} s "
                      "dropped")
            return None
        except Exception as exc:  # keep running whatever one frame does
            self.warn(f"frame at {frame.stamp_ns / 1e9:.3f} s failed: "
                      f"{type(exc).__name__}: {exc}")
            return None
        with timer("publish"):
            self.publish(result, frame.stamp_ns, frame_id)
        timer.ms["total"] = (time.perf_counter() - t0) * 1e3
        self.last_timings = dict(timer.ms)
        self.last_result = result
        self.processed += 1
        for note in result.outcome.notes:
            self.get_logger().debug(note)
        return result

    def publish(self, result: FrameResult, stamp_ns: int, frame_id: str) -> None:
        """Publish one frame's grids, path and panel, stamped ``stamp_ns``, in ``frame_id``."""
        kit, grid = self.kit, self.settings.grid
        header = header_msg(kit, stamp_ns, frame_id)
        self.pub_observed.publish(occupancy_grid_msg(kit, result.observed, grid, header))
        self.pub_map.publish(occupancy_grid_msg(kit, result.completed, grid, header))
        self.pub_prob.publish(occupancy_grid_msg(kit, result.probability, grid, header))
        if result.has_goal:
            xy = result.path_xy if result.path_xy is not None else np.zeros((0, 2))
            self.pub_path.publish(path_msg(kit, xy, header))
            if result.goal_error:
                self.warn(f"{self.resolve_topic_name(self.params['topics.goal'])}: "
                          f"{result.goal_error}; published the maps and an empty Path")
            elif result.path_xy is None:
                self.warn(f"no path to the goal {result.outcome.goal_xy} m: published an empty "
                          "Path")
        if self.pub_panel is not None:
            from service.render import encode_png, render_panel

            png = encode_png(render_panel(result.outcome))
            self.pub_panel.publish(compressed_png_msg(kit, png, header))

    def destroy_node(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._worker is not None:
            self._worker.join(timeout=30)
        super().destroy_node()


def spin(models: Models, ros_args: list[str]) -> int:
    """Run the node until Ctrl-C / shutdown (``imagine ros``); ``ros_args`` are passed to
    ``rclpy.init`` (``--ros-args -p name:=value -r __ns:=/robot``)."""
    from rclpy.executors import ExternalShutdownException

    from service.models import warm_up

    warm_up(models, DEFAULT_GRID)  # compile A*, run the models once: the first frame is fast
    rclpy.init(args=["imagine", *ros_args])
    node: ImagineNode | None = None
    try:
        node = ImagineNode(models)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0

