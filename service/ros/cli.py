"""``imagine ros`` (the live rclpy node) and ``imagine bag`` (replay a rosbag2 or a SemanticKITTI
sequence into an MCAP). Building the parsers imports neither torch nor rclpy nor rosbags: every
heavy import is inside the command functions."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from perception.cli_util import CliError, at_least

if TYPE_CHECKING:
    from planning.pipeline import Models

__all__ = ["register"]

_DEFAULT_TOPICS = {
    "cloud": "/points", "left": "/stereo/left/image_rect", "right": "/stereo/right/image_rect",
    "left-info": "/stereo/left/camera_info", "right-info": "/stereo/right/camera_info",
    "labels": "/stereo/left/labels", "goal": "/goal_pose",
}  # fmt: skip


def _model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("models")
    g.add_argument("--weights", type=Path, default=None,
                   help="inpainting checkpoint (default inpaint.pt in $IMAGINE_WEIGHTS_DIR, else "
                   "weights/); needed for unknown=inpaint")
    g.add_argument("--seg-weights", type=Path, default=None,
                   help="segmentation checkpoint for images without labels (default the shipped "
                   "segmenter.pt when present)")
    g.add_argument("--no-segmenter", action="store_true",
                   help="load no segmentation model: labels must come with the data")
    g.add_argument("--device", default="cpu", help="torch device: cpu or cuda (cpu)")
    g.add_argument("--geometry", choices=("auto", "on", "off"), default="auto",
                   help="ground-model obstacles overruling labels: auto = for segmenter labels")
    g.add_argument("--torch-threads", type=at_least(int, 0), default=1,
                   help="torch intra-op threads (1; 0 = torch's default)")


def register(sub: argparse._SubParsersAction) -> None:
    ros = sub.add_parser(
        "ros",
        help="run the ROS 2 node: PointCloud2 / stereo + goal in, OccupancyGrids + Path out",
        description=(
            "An rclpy node (needs the [ros] extra: pip install 'planning-by-imagining[ros]'). "
            "Subscribes to a labelled PointCloud2 (or a cloud plus a camera labels/colour "
            "Image and CameraInfo), or to a rectified stereo pair with CameraInfo, and a "
            "geometry_msgs/PoseStamped goal; publishes the observed map, the completed map "
            "and the obstacle probability as nav_msgs/OccupancyGrid and the plan as "
            "nav_msgs/Path, stamped like the input. Topics, frames, QoS and the unknown "
            "policy are ROS parameters: imagine ros --ros-args -p unknown:=free "
            "-p topics.cloud:=/velodyne_points (see README 'Use from ROS 2')."
        ),
    )
    _model_options(ros)
    ros.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                     help="everything after it goes to ROS (-p name:=value, -r __ns:=/robot, "
                     "--params-file FILE)")
    ros.set_defaults(func=run_ros)

    bag = sub.add_parser(
        "bag",
        help="replay a rosbag2 (MCAP / sqlite3) or a SemanticKITTI sequence into an MCAP",
        description=(
            "Runs every frame of SOURCE through the pipeline and writes the observed map, the "
            "completed map, the obstacle probability (nav_msgs/OccupancyGrid), the plan "
            "(nav_msgs/Path) and the PNG panel (sensor_msgs/CompressedImage) to OUT, stamped "
            "like the input. OUT ending in .mcap is one MCAP file (Foxglove opens it), "
            "otherwise a rosbag2 folder. Resumable: a rerun with the same options continues "
            "from the last finished chunk; OUT appears only when complete. Needs rosbags "
            "(the [bag] extra), not rclpy."
        ),
    )
    bag.add_argument("source", type=Path,
                     help="rosbag2 folder, .mcap or .db3 file, or a SemanticKITTI sequence folder "
                     "(velodyne/, labels/ or image_2/, calib.txt)")
    bag.add_argument("--out", type=Path, required=True,
                     help="output: FILE.mcap, or a folder for a rosbag2")
    bag.add_argument("--seq", default=None, help="sequence name when SOURCE is a data set root")
    bag.add_argument("--goal", default=None,
                     help="goal 'x,y' in metres (grid frame: x forward, y left) for every frame; "
                     "default: the latest PoseStamped on --goal-topic")
    bag.add_argument("--unknown", choices=("inpaint", "free", "occupied"), default="inpaint",
                     help="how unknown cells are planned (inpaint)")
    bag.add_argument("--input", choices=("lidar", "stereo"), default="lidar",
                     help="which sensor is planned on (lidar)")
    bag.add_argument("--lidar-labels", choices=("field", "image", "segment"), default="field",
                     help="bag lidar classes: the cloud's label field (default), a labels Image "
                     "(--labels-topic), or the segmenter on --left-topic")
    bag.add_argument("--stereo-labels", action="store_true",
                     help="bag stereo frames come with a labels Image (--labels-topic)")
    bag.add_argument("--label-field", default="label", help="PointCloud2 label field (label)")
    bag.add_argument("--label-ids", choices=("auto", "raw", "train"), default="auto",
                     help="label values: SemanticKITTI raw ids, train ids 0..19, or guessed")
    for role, default in _DEFAULT_TOPICS.items():
        bag.add_argument(f"--{role}-topic", default=default, help=f"input topic ({default})")
    bag.add_argument("--velo-to-camera", default=None,
                     help="12 comma-separated numbers, velodyne -> rectified left camera "
                     "(3 x 4 row-major; default the nominal KITTI mount); bags only")
    bag.add_argument("--slop", type=at_least(float, 0.0), default=0.05,
                     help="stamp tolerance of synchronised topics, seconds (0.05; 0 = exact)")
    bag.add_argument("--latest-camera-info", action="store_true",
                     help="use the latest CameraInfo instead of matching it by stamp")
    bag.add_argument("--imagined-cost", type=at_least(float, 0.0), default=None,
                     help="lambda of an imagined cell's cost 1 + lambda * -log(1 - p) (2)")
    bag.add_argument("--robot-radius", type=at_least(float, 0.0), default=0.0,
                     help="robot radius, m (0)")
    bag.add_argument("--inflation-radius", type=at_least(float, 0.0), default=0.0,
                     help="inflation radius, m (0)")
    bag.add_argument("--frame-id", default="",
                     help="frame of the outputs (default the input's, 'velodyne' if empty)")
    bag.add_argument("--no-panel", action="store_true", help="do not write the PNG panel")
    bag.add_argument("--chunk-frames", type=at_least(int, 1), default=25,
                     help="frames per resumable chunk (25)")
    bag.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="storage of a folder output (mcap)")
    bag.add_argument("--distro", choices=("humble", "jazzy", "kilted"), default="jazzy",
                     help="message types for bags without definitions and for the output (jazzy)")
    bag.add_argument("--overwrite", action="store_true", help="redo an existing OUT")
    bag.add_argument("--no-progress", action="store_true", help="no progress bar")
    _model_options(bag)
    bag.set_defaults(func=run_bag)


def _load_models(args: argparse.Namespace, need_inpainter: bool) -> Models:
    from service.models import load_models
    from service.settings import ServiceSettings

    if args.torch_threads:
        import torch

        torch.set_num_threads(args.torch_threads)
    settings = ServiceSettings(
        weights=args.weights, require_weights=need_inpainter and args.weights is not None,
        seg_weights=args.seg_weights, segmenter=not args.no_segmenter, device=args.device,
        geometry=args.geometry,
    )  # fmt: skip
    return load_models(settings)


def run_ros(args: argparse.Namespace) -> int:
    try:
        import rclpy  # noqa: F401
    except ImportError as exc:
        raise CliError(
            f"rclpy is not installed ({exc}): pip install 'planning-by-imagining[ros]' (the "
            "ROS 2 wheels), or run inside a sourced ROS 2 environment"
        ) from None
    ros_args = list(args.ros_args)
    if ros_args and ros_args[0] != "--ros-args":
        ros_args = ["--ros-args", *ros_args]
    models = _load_models(args, need_inpainter=True)
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    from service.ros.node import spin

    try:
        return spin(models, ros_args)
    except (InvalidParameterTypeException, ParameterException) as exc:
        raise CliError(str(exc).splitlines()[0]) from None


def run_bag(args: argparse.Namespace) -> int:
    try:
        import rosbags  # noqa: F401
    except ImportError as exc:
        raise CliError(f"rosbags is not installed ({exc}): pip install "
                       "'planning-by-imagining[bag]'") from None
    import numpy as np

    from perception.io.decode import parse_xy
    from planning.belief import DEFAULT_TRUST, Footprint, TrustConfig
    from planning.pipeline import UnknownMode
    from service.ros.bag import BagTopics, ReplayOptions, replay
    from service.ros.frames import NOMINAL_VELO_TO_CAMERA, DecodeConfig, PlanSettings

    goal = None
    if args.goal is not None:
        try:
            goal = parse_xy(args.goal, "goal")
        except Exception as exc:  # InputError
            raise CliError(f"--goal: {getattr(exc, 'reason', exc)}") from None
    tr = NOMINAL_VELO_TO_CAMERA
    if args.velo_to_camera:
        try:
            tr = np.array([float(v) for v in args.velo_to_camera.split(",")])
        except ValueError:
            raise CliError("--velo-to-camera: expected 12 comma-separated numbers") from None
    if np.size(tr) != 12:
        raise CliError(f"--velo-to-camera: expected 12 numbers, got {np.size(tr)}")
    decode = DecodeConfig(input=args.input, lidar_labels=args.lidar_labels,
                          label_field=args.label_field, ids=args.label_ids,
                          stereo_labels=args.stereo_labels, velo_to_camera=tr,
                          sync_camera_info=not args.latest_camera_info)  # fmt: skip
    settings = PlanSettings(
        unknown=UnknownMode(args.unknown),
        trust=TrustConfig(lam=DEFAULT_TRUST.lam if args.imagined_cost is None
                          else args.imagined_cost, kind=DEFAULT_TRUST.kind),
        footprint=Footprint(robot_radius_m=args.robot_radius,
                            inflation_radius_m=max(args.robot_radius, args.inflation_radius)),
    )  # fmt: skip
    topics = BagTopics(cloud=args.cloud_topic, left=args.left_topic, right=args.right_topic,
                       left_info=args.left_info_topic, right_info=args.right_info_topic,
                       labels=args.labels_topic, goal=args.goal_topic)  # fmt: skip
    opts = ReplayOptions(decode=decode, settings=settings, topics=topics, goal=goal,
                         slop_s=args.slop, frame_id=args.frame_id, panel=not args.no_panel,
                         chunk_frames=args.chunk_frames, distro=args.distro,
                         storage=args.storage, seq=args.seq)  # fmt: skip
    if args.out.exists() and not args.overwrite:
        print(f"imagine bag: {args.out} exists (a finished replay): nothing to do; "
              "--overwrite redoes it")
        return 0
    models = _load_models(args, need_inpainter=args.unknown == "inpaint")
    s = replay(args.source, args.out, models, opts, progress=not args.no_progress,
               overwrite=args.overwrite)
    for w in s.warnings[:20]:
        print(f"imagine bag: warning: {w}")
    if len(s.warnings) > 20:
        print(f"imagine bag: ... and {len(s.warnings) - 20} more warnings")
    stages = ", ".join(f"{k} {v:.0f}" for k, v in s.stage_ms.items())
    print(f"wrote {s.out}: {s.frames} frames ({s.resumed_from} from an earlier run), "
          f"{s.maps_only} without a goal, {s.goal_errors} with a refused goal, {s.no_path} "
          f"without a path; {s.frames - s.resumed_from} frames in {s.seconds:.1f} s = "
          f"{s.frames_per_s:.2f} frames/s (median ms: {stages})")
    return 0
