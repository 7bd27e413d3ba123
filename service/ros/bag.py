"""``imagine bag``: replay a rosbag2 (MCAP or sqlite3) or a SemanticKITTI-layout sequence through
the pipeline and write the results as a new MCAP (works with ``rosbags`` alone, no rclpy).

Input: a rosbag2 folder (``metadata.yaml``) or its ``.mcap`` / ``.db3`` file, with the same
topics the node subscribes to (``BagTopics``), matched into frames by the same stamp matcher;
or a SemanticKITTI sequence folder (``velodyne/NNNNNN.bin`` with ``labels/NNNNNN.label``, or
``image_2/`` (+ ``image_3/`` for stereo) for the segmenter, ``calib.txt``; stamps from
``times.txt``, else 0.1 s a frame). Goal: ``ReplayOptions.goal`` for every frame, else the
latest ``geometry_msgs/PoseStamped`` on the goal topic recorded before the frame.

Output (``--out``): per frame ``nav_msgs/OccupancyGrid`` on the observed, completed and
probability topics, ``nav_msgs/Path`` (when there is a goal; empty without a path) and the PNG
panel as ``sensor_msgs/CompressedImage`` (``service.render``), all stamped with the input
frame's header stamp (also the log time). A path ending in ``.mcap`` is one MCAP file (what
Foxglove opens); anything else is a rosbag2 folder (``ros2 bag play`` it; MCAP storage by
default, its ``.mcap`` file opens in Foxglove too).

Resumable: frames are written in chunks of ``chunk_frames`` to ``.OUT.partial/chunk-NNNNNN``
(a temporary name until the chunk is complete), and ``progress.json`` there records the
finished chunks with the input and options they came from. A rerun with the same input and
options continues after the last finished chunk (other options: a clear error); at the end
the chunks are merged into the output, which is renamed into place in one step, so ``OUT``
never exists half-written.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from perception.atomic import atomic_write_json
from perception.errors import InputError, ModelUnavailable
from perception.io import Sequence, nominal_kitti_calib
from planning.pipeline import LidarInput, Models, SensorInput, StereoInput, Timer, UnknownMode
from service.ros.frames import (
    DecodeConfig,
    FrameAssembler,
    FrameError,
    FrameResult,
    InputKind,
    PlanSettings,
    decode_frame,
    goal_problem,
    ids_to_train,
    plan_frame,
)
from service.ros.messages import (
    MessageKit,
    compressed_png_msg,
    header_msg,
    occupancy_grid_msg,
    path_msg,
    rosbags_kit,
)

__all__ = ["BagTopics", "ReplayOptions", "ReplaySummary", "replay", "OUTPUT_TYPES", "typestore"]

OUTPUT_TYPES: dict[str, str] = {
    "observed": "nav_msgs/msg/OccupancyGrid",
    "map": "nav_msgs/msg/OccupancyGrid",
    "probability": "nav_msgs/msg/OccupancyGrid",
    "path": "nav_msgs/msg/Path",
    "panel": "sensor_msgs/msg/CompressedImage",
}
"""Output role -> message type (topics: ``BagTopics``)."""
INPUT_TYPES: dict[str, str] = {
    "cloud": "sensor_msgs/msg/PointCloud2", "left": "sensor_msgs/msg/Image",
    "right": "sensor_msgs/msg/Image", "labels": "sensor_msgs/msg/Image",
    "left_info": "sensor_msgs/msg/CameraInfo", "right_info": "sensor_msgs/msg/CameraInfo",
    "goal": "geometry_msgs/msg/PoseStamped",
}  # fmt: skip
_PROGRESS_FORMAT = 1
_KITTI_DT_S = 0.1


@dataclass(frozen=True)
class BagTopics:
    """Topic names read from the input bag and written to the output (the node's defaults,
    absolute)."""

    cloud: str = "/points"
    left: str = "/stereo/left/image_rect"
    right: str = "/stereo/right/image_rect"
    left_info: str = "/stereo/left/camera_info"
    right_info: str = "/stereo/right/camera_info"
    labels: str = "/stereo/left/labels"
    goal: str = "/goal_pose"
    observed: str = "/imagine/observed_map"
    map: str = "/imagine/map"
    probability: str = "/imagine/obstacle_probability"
    path: str = "/imagine/plan"
    panel: str = "/imagine/panel"

    def of(self, role: str) -> str:
        return str(getattr(self, role))


def typestore(distro: str = "jazzy") -> Any:
    """rosbags' typestore of a ROS 2 distribution (humble, jazzy, kilted)."""
    from rosbags.typesys import Stores, get_typestore

    stores = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY,
              "kilted": Stores.ROS2_KILTED}  # fmt: skip
    if distro not in stores:
        raise ValueError(f"distro must be one of {', '.join(stores)}, got {distro!r}")
    return get_typestore(stores[distro])


@dataclass(frozen=True)
class ReplayOptions:
    """Everything that decides a replay's output (a resumed run must use the same).

    goal: metres in the grid frame for every frame (None: from the goal topic). slop_s: stamp
    tolerance of synchronised topics (0 = exact). frame_id: of the outputs ('' = the input's,
    'velodyne' when empty). panel: write the PNG panel. chunk_frames: frames per resumable
    chunk. distro: typestore for bags without message definitions and for the output.
    storage: 'mcap' or 'sqlite3' for a folder output. seq: sequence name under a data set root.
    """

    decode: DecodeConfig = field(default_factory=DecodeConfig)
    settings: PlanSettings = field(default_factory=PlanSettings)
    topics: BagTopics = field(default_factory=BagTopics)
    goal: tuple[float, float] | None = None
    slop_s: float = 0.05
    queue_size: int = 10
    frame_id: str = ""
    panel: bool = True
    chunk_frames: int = 25
    distro: str = "jazzy"
    storage: str = "mcap"
    seq: str | None = None

    def __post_init__(self) -> None:
        if self.chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        if not (math.isfinite(self.slop_s) and self.slop_s >= 0):
            raise ValueError(f"slop must be a finite number of seconds >= 0, got {self.slop_s}")
        if self.storage not in ("mcap", "sqlite3"):
            raise ValueError(f"storage must be mcap or sqlite3, got {self.storage!r}")
        if self.goal is not None:
            problem = goal_problem(self.settings.grid, self.goal)
            if problem:
                raise ValueError(f"--goal: {problem}")

    def key(self, models: Models) -> dict[str, Any]:
        """A JSON description of the options and the model (progress.json compares it)."""
        d = self.decode
        s = self.settings
        model = None
        if s.unknown is UnknownMode.INPAINT and models.inpainter is not None:
            model = [str(models.inpainter.name), str(models.inpainter.version)]
        return {
            "decode": {"input": d.input.value, "lidar_labels": d.lidar_labels.value,
                       "label_field": d.label_field, "ids": d.ids.value,
                       "stereo_labels": d.stereo_labels,
                       "velo_to_camera": [round(float(v), 12) for v in d.velo_to_camera.ravel()],
                       "sync_camera_info": d.sync_camera_info},
            "plan": {"unknown": s.unknown.value, "trust": [s.trust.lam, s.trust.kind.value,
                                                           s.trust.lethal_p],
                     "footprint": asdict(s.footprint), "corner_cutting": s.corner_cutting,
                     "grid": s.grid.to_dict(), "model": model,
                     "geometry": models.geometry},
            "topics": asdict(self.topics),
            "goal": list(self.goal) if self.goal is not None else None,
            "slop_s": self.slop_s, "queue_size": self.queue_size, "frame_id": self.frame_id,
            "panel": self.panel, "chunk_frames": self.chunk_frames, "distro": self.distro,
            "storage": self.storage, "seq": self.seq,
        }  # fmt: skip


@dataclass
class ReplaySummary:
    """What a replay did. frames: frames in the output; resumed_from: frames already done by
    an earlier run; maps_only: frames without a goal to plan to; goal_errors: frames whose goal
    was refused (maps written, path empty); no_path: goal unreachable; seconds: this run's wall
    time; stage_ms: median milliseconds per pipeline stage over this run's frames."""

    out: Path
    frames: int = 0
    resumed_from: int = 0
    maps_only: int = 0
    goal_errors: int = 0
    no_path: int = 0
    seconds: float = 0.0
    stage_ms: dict[str, float] = field(default_factory=dict)
    already_done: bool = False
    warnings: list[str] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        n = self.frames - self.resumed_from
        return n / self.seconds if self.seconds > 0 else 0.0


@dataclass
class _Item:
    """One frame to plan: ``load(notes)`` decodes its input (only when it is planned)."""

    index: int
    stamp_ns: int
    frame_id: str
    load: Callable[[list[str]], SensorInput]
    goal: tuple[float, float] | None
    goal_frame: str = ""


# -- sources ---------------------------------------------------------------------------------
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class _BagSource:
    """A rosbag2 read with rosbags' AnyReader, its frames assembled as the node does."""

    def __init__(self, path: Path, opts: ReplayOptions) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        self.path, self.opts = path, opts
        try:
            self.reader = AnyReader([path], default_typestore=typestore(opts.distro))
            self.reader.open()
        except FileNotFoundError:
            raise
        except (AnyReaderError, OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: not a readable rosbag2 ({_first_line(exc)})") from None
        conns = self.reader.connections
        have = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in conns)) or "no topics"
        cfg = opts.decode
        self.by_topic: dict[str, str] = {}
        self.conns: list[Any] = []
        roles = list(cfg.roles()) + ([] if opts.goal is not None else ["goal"])
        for role in roles:
            topic = opts.topics.of(role)
            found = [c for c in conns if c.topic == topic]
            if not found:
                if role == "goal":
                    self.close()
                    raise ValueError(
                        f"{path}: no goal: pass --goal x,y, or record "
                        f"geometry_msgs/msg/PoseStamped on {topic} (--goal-topic); the bag "
                        f"has: {have}")
                self.close()
                flag = role.replace("_", "-")
                raise ValueError(f"{path}: no topic {topic} ({INPUT_TYPES[role]}) for the {role}"
                                 f" input (--{flag}-topic); the bag has: {have}")
            wrong = [c for c in found if c.msgtype != INPUT_TYPES[role]]
            if wrong:
                self.close()
                raise ValueError(f"{path}: topic {topic} is {wrong[0].msgtype}, expected "
                                 f"{INPUT_TYPES[role]}")
            if topic in self.by_topic:
                self.close()
                raise ValueError(f"topic {topic} is given for both {self.by_topic[topic]} and "
                                 f"{role}")
            self.by_topic[topic] = role
            self.conns += found
        trigger = opts.topics.of(cfg.trigger)
        self.total = sum(c.msgcount for c in self.conns if c.topic == trigger)
        files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
        self.fingerprint = [[p.name, p.stat().st_size, int(p.stat().st_mtime)] for p in files]
        self.assembler = FrameAssembler(cfg, int(round(opts.slop_s * 1e9)), opts.queue_size)

    def close(self) -> None:
        if getattr(self.reader, "stack", None) is not None:
            self.reader.close()

    def _messages(self) -> Iterator[tuple[Any, Any]]:
        """(connection, decoded message) in log-time order; a corrupt message is a ValueError."""
        from rosbags.highlevel import AnyReaderError

        it = self.reader.messages(connections=self.conns)
        while True:
            try:
                item = next(it, None)
                if item is None:
                    return
                conn, _, raw = item
                msg = self.reader.deserialize(raw, conn.msgtype)
            except (AnyReaderError, OSError, ValueError, KeyError) as exc:
                raise ValueError(f"{self.path}: a message cannot be read "
                                 f"({_first_line(exc)})") from None
            yield conn, msg

    def __iter__(self) -> Iterator[_Item]:
        goal: tuple[float, float] | None = self.opts.goal
        goal_frame = ""
        index = 0
        for conn, msg in self._messages():
            role = self.by_topic[conn.topic]
            if role == "goal":
                goal = (float(msg.pose.position.x), float(msg.pose.position.y))
                goal_frame = str(msg.header.frame_id)
                continue
            for frame in self.assembler.push(role, msg):
                def load(notes: list[str], frame: Any = frame) -> SensorInput:
                    return decode_frame(frame, self.opts.decode, notes)

                yield _Item(index, frame.stamp_ns, frame.frame_id, load, goal, goal_frame)
                index += 1

    def why_empty(self) -> str:
        pending = ", ".join(f"{self.opts.topics.of(k)}: {v}"
                            for k, v in self.assembler.matcher.pending().items())
        return (f"no complete frame in {self.path}: no messages matched within "
                f"{self.opts.slop_s:g} s (still queued: {pending})")


class _SequenceSource:
    """A SemanticKITTI-layout sequence folder (``perception.io.Sequence``)."""

    def __init__(self, path: Path, opts: ReplayOptions, models: Models) -> None:
        self.path, self.opts = path, opts
        if opts.seq is not None:
            self.seq = Sequence(path, opts.seq)
        elif (path / "velodyne").is_dir():
            self.seq = Sequence(path.parent, path.name)
            if self.seq.path.resolve() != path.resolve():
                self.seq = Sequence(path, path.name)
        else:
            raise ValueError(f"{path}: neither a rosbag2 (metadata.yaml, .mcap, .db3) nor a "
                             "SemanticKITTI sequence folder (velodyne/); for a data set root "
                             "pass --seq")
        self.frames = self.seq.frames
        if not self.frames:
            raise ValueError(f"{self.seq.path}: no velodyne/NNNNNN.bin scans")
        if opts.goal is None:
            raise ValueError(f"{self.seq.path}: a sequence has no goal topic: pass --goal x,y")
        cfg = opts.decode
        p = self.seq.path
        if cfg.input is InputKind.STEREO:
            for cam in (2, 3):
                if not self.seq.image_path(self.frames[0], cam).is_file():
                    raise ValueError(f"{p}: --input stereo needs image_{cam}/NNNNNN.png")
            if models.segmenter is None:
                raise ValueError(f"{p}: stereo frames have no per-pixel labels and no "
                                 f"segmentation model is loaded ({models.segmenter_error})")
        else:
            self.labelled = (p / "labels").is_dir()
            if not self.labelled:
                if not self.seq.image_path(self.frames[0], 2).is_file():
                    raise ValueError(f"{p}: no labels/ and no image_2/: the points have no "
                                     "classes")
                if models.segmenter is None:
                    raise ValueError(f"{p}: no labels/, so image_2 must be segmented, and no "
                                     f"segmentation model is loaded ({models.segmenter_error})")
        self.notes: list[str] = []
        if self.seq.calib_path.is_file():
            self.calib = self.seq.calib
        else:
            self.calib = nominal_kitti_calib()
            self.notes.append(f"{p}: no calib.txt, the nominal KITTI calibration is assumed")
        self.times: np.ndarray | None = None
        if self.seq.times_path.is_file():
            t = self.seq.times
            if len(t) > max(self.frames):
                self.times = t
        self.total = len(self.frames)
        self.fingerprint = [len(self.frames), self.frames[0], self.frames[-1],
                            int(self.seq.scan_path(self.frames[-1]).stat().st_mtime)]

    def close(self) -> None:
        pass

    def _load(self, fid: int, notes: list[str]) -> SensorInput:
        seq, cfg = self.seq, self.opts.decode
        try:
            if cfg.input is InputKind.STEREO:
                return StereoInput(left=seq.image(fid, 2), right=seq.image(fid, 3),
                                   pixel_train=None, calib=self.calib)
            points = seq.scan(fid)
            if self.labelled:
                train = ids_to_train(seq.labels(fid), cfg.ids, "labels", notes)
                return LidarInput(points=points, point_train=train, left=None, pixel_train=None,
                                  calib=self.calib, image_size=seq.image_size)
            left = seq.image(fid, 2)
            return LidarInput(points=points, point_train=None, left=left, pixel_train=None,
                              calib=self.calib, image_size=(left.shape[1], left.shape[0]))
        except (OSError, ValueError) as exc:
            raise FrameError("scan" if cfg.input is InputKind.LIDAR else "left",
                             f"frame {fid:06d}: {exc}") from None

    def __iter__(self) -> Iterator[_Item]:
        for index, fid in enumerate(self.frames):
            t = float(self.times[fid]) if self.times is not None else fid * _KITTI_DT_S

            def load(notes: list[str], fid: int = fid) -> SensorInput:
                return self._load(fid, notes)

            yield _Item(index, int(round(t * 1e9)), "velodyne", load, self.opts.goal)

    def why_empty(self) -> str:
        return f"{self.seq.path}: no frames"


def _open_source(source: Path, opts: ReplayOptions, models: Models) -> _BagSource | _SequenceSource:
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such file or folder")
    if source.is_file() or (source / "metadata.yaml").is_file():
        if source.is_file() and source.suffix not in (".mcap", ".db3"):
            raise ValueError(f"{source}: not a rosbag2 storage file (.mcap or .db3)")
        return _BagSource(source, opts)
    return _SequenceSource(source, opts, models)


# -- writing ---------------------------------------------------------------------------------
class _ChunkWriter:
    """One chunk (a rosbag2 folder, MCAP storage) of output messages."""

    def __init__(self, path: Path, ts: Any, topics: BagTopics, panel: bool,
                 storage: str = "mcap", custom: dict[str, str] | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.path = path
        self.ts = ts
        self.writer = Writer(path, version=9, storage_plugin=plugin)
        for k, v in (custom or {}).items():
            self.writer.set_custom_data(k, v)
        self.writer.open()
        self.conns: dict[str, Any] = {}
        for role, msgtype in OUTPUT_TYPES.items():
            if role == "panel" and not panel:
                continue
            self.conns[role] = self.writer.add_connection(topics.of(role), msgtype, typestore=ts)
        self.by_topic = {c.topic: c for c in self.conns.values()}

    def write(self, role: str, stamp_ns: int, msg: Any) -> None:
        data = self.ts.serialize_cdr(msg, OUTPUT_TYPES[role])
        self.writer.write(self.conns[role], stamp_ns, data)

    def write_raw(self, topic: str, stamp_ns: int, data: bytes | memoryview) -> None:
        self.writer.write(self.by_topic[topic], stamp_ns, data)

    def close(self) -> None:
        self.writer.close()


def _write_frame(w: _ChunkWriter, kit: MessageKit, result: FrameResult, stamp_ns: int,
                 frame_id: str, grid: Any, panel: bool) -> None:
    header = header_msg(kit, stamp_ns, frame_id)
    w.write("observed", stamp_ns, occupancy_grid_msg(kit, result.observed, grid, header))
    w.write("map", stamp_ns, occupancy_grid_msg(kit, result.completed, grid, header))
    w.write("probability", stamp_ns, occupancy_grid_msg(kit, result.probability, grid, header))
    if result.has_goal:
        xy = result.path_xy if result.path_xy is not None else np.zeros((0, 2))
        w.write("path", stamp_ns, path_msg(kit, xy, header))
    if panel:
        from service.render import encode_png, render_panel

        png = encode_png(render_panel(result.outcome))
        w.write("panel", stamp_ns, compressed_png_msg(kit, png, header))


def _describe_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _describe_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}")
    return out


def _merge(chunks: list[Path], dest: Path, ts: Any, opts: ReplayOptions,
           custom: dict[str, str]) -> None:
    from rosbags.rosbag2 import Reader

    w = _ChunkWriter(dest, ts, opts.topics, opts.panel, opts.storage, custom)
    try:
        for chunk in chunks:
            with Reader(chunk) as r:
                for conn, stamp, raw in r.messages():
                    w.write_raw(conn.topic, stamp, raw)
    finally:
        w.close()


def replay(source: str | Path, out: str | Path, models: Models, opts: ReplayOptions,
           progress: bool = True, overwrite: bool = False,
           log: Callable[[str], None] | None = None) -> ReplaySummary:
    """Replay ``source`` (rosbag2 or sequence folder) into ``out`` (module docstring).

    An ``out`` that exists is a finished replay: nothing is done (``already_done``) unless
    ``overwrite``. Raises ValueError / FileNotFoundError for input that cannot be replayed
    (missing topic, wrong type, no goal, a message that cannot be decoded: the frame and the
    topic are named) and for a partial output made with other options."""
    from tqdm import tqdm

    source, out = Path(source), Path(out)
    say = log or (lambda text: tqdm.write(text))
    summary = ReplaySummary(out=out)
    if out.exists() and not overwrite:
        summary.already_done = True
        return summary
    if opts.settings.unknown is UnknownMode.INPAINT and models.inpainter is None:
        raise ValueError(f"unknown=inpaint needs the inpainting model, which is not loaded "
                         f"({models.inpainter_error}); pass --unknown free or --weights")
    src = _open_source(source, opts, models)
    partial = out.parent / f".{out.name}.partial"
    key = {"format": _PROGRESS_FORMAT, "source": str(source.resolve()),
           "fingerprint": src.fingerprint, "options": opts.key(models)}
    progress_path = partial / "progress.json"
    state: dict[str, Any] = {"key": key, "frames": 0, "chunks": [], "counts": {}}
    if progress_path.is_file():
        old = json.loads(progress_path.read_text(encoding="utf-8"))
        if old.get("key") != key:
            src.close()
            diff = ", ".join(_describe_diff(old.get("key", {}), key)) or "format"
            raise ValueError(f"{partial} holds a partial replay of other input or options "
                             f"({diff} differ): rerun with the same ones, or delete it")
        state = old
    partial.mkdir(parents=True, exist_ok=True)
    for stale in partial.glob("*.tmp"):
        shutil.rmtree(stale)
    done = int(state["frames"])
    summary.resumed_from = done
    counts = {"maps_only": 0, "goal_errors": 0, "no_path": 0, **state.get("counts", {})}
    if done:
        say(f"resuming {out} after frame {done} ({len(state['chunks'])} chunk(s) in {partial})")
    for note in getattr(src, "notes", []):
        say(note)
    ts = typestore(opts.distro)
    kit = rosbags_kit(ts)
    grid = opts.settings.grid
    stages: dict[str, list[float]] = {}
    writer: _ChunkWriter | None = None
    in_chunk = 0
    seen = 0
    t0 = time.perf_counter()
    bar = tqdm(total=src.total, initial=done, unit="frame", disable=not progress,
               desc=f"imagine bag {source.name}")

    def finish_chunk() -> None:
        nonlocal writer, in_chunk
        assert writer is not None
        writer.close()
        name = writer.path.name.removesuffix(".tmp")
        os.replace(writer.path, partial / name)
        state["chunks"].append({"name": name, "frames": in_chunk})
        state["frames"] = int(state["frames"]) + in_chunk
        state["counts"] = counts
        atomic_write_json(progress_path, state)
        writer, in_chunk = None, 0

    try:
        for item in src:
            seen += 1
            if item.index < done:
                continue
            notes: list[str] = []
            timer = Timer()
            frame_id = opts.frame_id or item.frame_id or "velodyne"
            goal = item.goal
            if goal is not None and item.goal_frame and item.goal_frame != frame_id:
                summary.warnings.append(f"frame {item.index}: the goal is in frame "
                                        f"'{item.goal_frame}', the grid in '{frame_id}': "
                                        "maps only")
                goal = None
            try:
                with timer("decode"):
                    inp = item.load(notes)
                result = plan_frame(inp, goal, models, opts.settings, notes, timer)
            except FrameError as exc:
                topic = (opts.topics.of(exc.role) if hasattr(opts.topics, exc.role)
                         else exc.role)
                raise ValueError(f"frame {item.index} (stamp {item.stamp_ns / 1e9:.3f} s), "
                                 f"{topic}: {exc.reason}") from None
            except (InputError, ModelUnavailable) as exc:
                raise ValueError(f"frame {item.index} (stamp {item.stamp_ns / 1e9:.3f} s): "
                                 f"{exc.field}: {exc.reason}") from None
            if goal is None:
                counts["maps_only"] += 1
            elif result.goal_error:
                counts["goal_errors"] += 1
                summary.warnings.append(f"frame {item.index}: {result.goal_error}")
            elif result.path_xy is None:
                counts["no_path"] += 1
            if writer is None:
                chunk = partial / f"chunk-{len(state['chunks']):06d}.tmp"
                writer = _ChunkWriter(chunk, ts, opts.topics, opts.panel)
            with timer("write"):
                _write_frame(writer, kit, result, item.stamp_ns, frame_id, grid, opts.panel)
            for k, v in timer.ms.items():
                stages.setdefault(k, []).append(v)
            in_chunk += 1
            bar.update(1)
            if in_chunk >= opts.chunk_frames:
                finish_chunk()
        if writer is not None:
            finish_chunk()
    finally:
        bar.close()
        src.close()
        if writer is not None:  # interrupted mid-chunk: drop it, the next run redoes it
            try:
                writer.close()
            finally:
                shutil.rmtree(writer.path, ignore_errors=True)
    if seen == 0 or int(state["frames"]) == 0:
        raise ValueError(src.why_empty())
    # Merge the chunks and move the result into place in one rename.
    final_tmp = partial / "final.tmp"
    if final_tmp.exists():
        shutil.rmtree(final_tmp)
    final_tmp.mkdir()
    bag_dir = final_tmp / (out.stem if out.suffix == ".mcap" else out.name)
    chunks = [partial / c["name"] for c in state["chunks"]]
    custom = {"planning_by_imagining": json.dumps(key, sort_keys=True)}
    single = out.suffix == ".mcap"
    merge_opts = opts if not single else _with_storage(opts, "mcap")
    _merge(chunks, bag_dir, ts, merge_opts, custom)
    if single:
        produced = bag_dir / f"{bag_dir.name}.mcap"
        os.replace(produced, out)
    else:
        if out.exists():  # overwrite: the new output is complete before the old one goes
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        os.rename(bag_dir, out)
    shutil.rmtree(partial)
    summary.frames = int(state["frames"])
    summary.maps_only = counts["maps_only"]
    summary.goal_errors = counts["goal_errors"]
    summary.no_path = counts["no_path"]
    summary.seconds = time.perf_counter() - t0
    summary.stage_ms = {k: statistics.median(v) for k, v in stages.items()}
    return summary


def _with_storage(opts: ReplayOptions, storage: str) -> ReplayOptions:
    from dataclasses import replace

    return replace(opts, storage=storage)

