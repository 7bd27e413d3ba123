"""``imagine bag``: rosbag2 (MCAP, sqlite3) and SemanticKITTI-sequence replays, read back message
for message and compared with ``planning.pipeline.plan`` on the same input; resuming; errors.

Needs ``rosbags`` (the ``[bag]`` extra), not rclpy."""

from __future__ import annotations

import re
import shutil
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from perception.io import format_calib_text, kitti_image_size, nominal_kitti_calib
from perception.io.calib import Calib
from perception.labels import raw_to_train
from planning.pipeline import LidarInput, Models, UnknownMode
from service.cli import main
from service.models import load_models
from service.ros.frames import DecodeConfig, FrameResult, PlanSettings, plan_frame
from service.settings import ServiceSettings
from tests.service.conftest import WALL_X, tiny_scan

pytest.importorskip("rosbags", reason="rosbags is not installed (pip install -e '.[bag]')")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from service.ros import bag as bagmod  # noqa: E402
from service.ros.bag import BagTopics, ReplayOptions, replay, typestore  # noqa: E402
from service.ros.messages import (  # noqa: E402
    arrays_to_cloud,
    calib_from_projections,
    header_msg,
    occupancy_grid_values,
    path_points,
    pose_stamped_msg,
    rosbags_kit,
    stamp_ns,
)

TS = typestore("jazzy")
KIT = rosbags_kit(TS)
ROOT = Path(__file__).resolve().parents[2]
OUT_TOPICS = BagTopics()
GRID_TOPICS = (OUT_TOPICS.observed, OUT_TOPICS.map, OUT_TOPICS.probability)


def scans(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n tiny scans, each a little different (the wall moves 0.4 m a frame)."""
    out = []
    for i in range(n):
        pts, lab = tiny_scan()
        pts = pts.copy()
        pts[lab == 50, 0] += 0.4 * i
        out.append((pts, lab))
    return out


def write_bag(path: Path, frames: list[tuple[np.ndarray, np.ndarray | None]], stamps: list[int],
              goals: list[tuple[int, float, float]] = (), storage: str = "mcap",
              cloud_topic: str = "/points", cloud_type: str = "sensor_msgs/msg/PointCloud2",
              goal_frame: str = "velodyne") -> Path:
    """A rosbag2 with clouds (log time = header stamp) and PoseStamped goals, by rosbags."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cloud = w.add_connection(cloud_topic, cloud_type, typestore=TS)
        goal = (w.add_connection("/goal_pose", "geometry_msgs/msg/PoseStamped", typestore=TS)
                if goals else None)
        events: list[tuple[int, Any, str, Any]] = []
        for (pts, lab), ns in zip(frames, stamps, strict=True):
            h = header_msg(KIT, ns, "velodyne")
            msg = (arrays_to_cloud(KIT, pts, lab, h) if cloud_type.endswith("PointCloud2")
                   else pose_stamped_msg(KIT, 1.0, 0.0, h))
            events.append((ns, cloud, cloud_type, msg))
        for ns, x, y in goals:
            events.append((ns, goal, "geometry_msgs/msg/PoseStamped",
                           pose_stamped_msg(KIT, x, y, header_msg(KIT, ns, goal_frame))))
        for ns, conn, msgtype, msg in sorted(events, key=lambda e: e[0]):
            w.write(conn, ns, TS.serialize_cdr(msg, msgtype))
    return path


def read_bag(path: Path) -> list[tuple[str, int, Any]]:
    """(topic, log time, decoded message) in the bag's order."""
    with AnyReader([path]) as r:
        return [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]


def by_topic(messages: list[tuple[str, int, Any]]) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    for topic, t, msg in messages:
        out.setdefault(topic, []).append((t, msg))
    return out


def expected(pts: np.ndarray, lab: np.ndarray, goal: tuple[float, float] | None, models: Models,
             unknown: UnknownMode, calib: Calib | None = None,
             size: tuple[int, int] | None = None) -> FrameResult:
    """The library's answer for one scan, built without any message code."""
    calib = calib or nominal_kitti_calib()
    inp = LidarInput(pts, raw_to_train(lab), None, None, calib,
                     size or kitti_image_size(calib.focal))
    return plan_frame(inp, goal, models, PlanSettings(unknown=unknown))


def assert_frame(msgs: dict[str, list[tuple[int, Any]]], i: int, stamp: int,
                 want: FrameResult) -> None:
    """Frame i of a replay's output holds ``want``'s layers and path, stamped ``stamp``."""
    for topic, layer in zip(GRID_TOPICS, (want.observed, want.completed, want.probability),
                            strict=True):
        t, msg = msgs[topic][i]
        assert t == stamp and stamp_ns(msg.header) == stamp
        assert msg.header.frame_id == "velodyne"
        assert (msg.info.origin.position.x, msg.info.origin.position.y) == (0.0, -25.6)
        np.testing.assert_array_equal(occupancy_grid_values(msg), layer)
    if want.has_goal:
        t, path = msgs[OUT_TOPICS.path][i]
        assert t == stamp
        if want.path_xy is None:
            assert path.poses == []
        else:
            np.testing.assert_allclose(path_points(path), want.path_xy)


def mcap_schemas_and_channels(path: Path) -> tuple[dict[int, tuple[str, str]], list[tuple]]:
    """Walk an MCAP file's top-level records (as Foxglove reads them): schemas {id: (name,
    encoding)} and channels [(topic, message encoding, schema id)]; checks magic and footer."""
    data = path.read_bytes()
    magic = b"\x89MCAP0\r\n"
    assert data[:8] == magic and data[-8:] == magic, "not a complete MCAP file"
    pos, end = 8, len(data) - 8
    schemas: dict[int, tuple[str, str]] = {}
    channels: list[tuple] = []
    ops = set()

    def string(buf: bytes, at: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", buf, at)
        return buf[at + 4: at + 4 + n].decode(), at + 4 + n

    while pos < end:
        op, length = struct.unpack_from("<BQ", data, pos)
        body = data[pos + 9: pos + 9 + length]
        ops.add(op)
        if op == 0x03:
            (sid,) = struct.unpack_from("<H", body, 0)
            name, at = string(body, 2)
            enc, at = string(body, at)
            schemas[sid] = (name, enc)
        elif op == 0x04:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, at = string(body, 4)
            enc, at = string(body, at)
            channels.append((topic, enc, sid))
        pos += 9 + length
    assert 0x02 in ops, "no footer record"
    return schemas, channels


@pytest.fixture(scope="module")
def tiny_models(tiny_weights: Path) -> Models:
    return load_models(ServiceSettings(weights=tiny_weights, require_weights=True,
                                       segmenter=False))


# -- round trips -----------------------------------------------------------------------------
def test_mcap_bag_round_trip_message_for_message(tmp_path: Path, tiny_models: Models) -> None:
    frames = scans(3)
    stamps = [1_000_000_000 + i * 100_000_000 for i in range(3)]
    # Goal 30 m ahead from the start; between frames 1 and 2 a goal inside the wall.
    goals = [(500_000_000, 30.0, 0.0), (1_150_000_000, WALL_X + 0.8 + 0.1, 3.0)]
    src = write_bag(tmp_path / "in", frames, stamps, goals)
    out = tmp_path / "out.mcap"
    s = replay(src, out, tiny_models, ReplayOptions(chunk_frames=2), progress=False)
    assert (s.frames, s.resumed_from, s.goal_errors) == (3, 0, 1)
    assert not (tmp_path / ".out.mcap.partial").exists()
    msgs = by_topic(read_bag(out))
    assert {k: len(v) for k, v in msgs.items()} == {
        OUT_TOPICS.observed: 3, OUT_TOPICS.map: 3, OUT_TOPICS.probability: 3,
        OUT_TOPICS.path: 3, OUT_TOPICS.panel: 3}  # fmt: skip
    for i, ((pts, lab), ns) in enumerate(zip(frames, stamps, strict=True)):
        goal = (30.0, 0.0) if i < 2 else (WALL_X + 0.9, 3.0)
        want = expected(pts, lab, goal, tiny_models, UnknownMode.INPAINT)
        assert_frame(msgs, i, ns, want)
        t, panel = msgs[OUT_TOPICS.panel][i]
        assert t == ns and panel.format == "png" and bytes(panel.data[:4]) == b"\x89PNG"
    # The inpainter filled cells: the completed map has imagined values 1..99.
    completed = occupancy_grid_values(msgs[OUT_TOPICS.map][0][1])
    assert np.any((completed > 0) & (completed < 100))
    assert len(msgs[OUT_TOPICS.path][2][1].poses) == 0  # the refused goal: an empty Path
    # What Foxglove needs: ros2msg schemas and cdr channels for every output topic.
    schemas, channels = mcap_schemas_and_channels(out)
    assert {t for t, _, _ in channels} == set(msgs)
    for _, enc, sid in channels:
        assert enc == "cdr" and schemas[sid][1] == "ros2msg"
    assert {n for n, _ in schemas.values()} >= {"nav_msgs/msg/OccupancyGrid", "nav_msgs/msg/Path"}


def test_sqlite3_bag_to_a_rosbag2_folder_through_the_cli(tmp_path: Path, tiny_weights: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    frames = scans(2)
    stamps = [5_000_000_000, 5_100_000_000]
    src = write_bag(tmp_path / "in_sqlite", frames, stamps, storage="sqlite3")
    assert list(src.glob("*.db3"))
    out = tmp_path / "replayed"
    rc = main(["bag", str(src), "--out", str(out), "--goal", "30,0", "--unknown", "free",
               "--weights", str(tiny_weights), "--no-segmenter", "--storage", "sqlite3",
               "--no-progress", "--no-panel"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    assert (out / "metadata.yaml").is_file() and list(out.glob("*.db3"))
    msgs = by_topic(read_bag(out))
    assert OUT_TOPICS.panel not in msgs
    models = Models()
    for i, ((pts, lab), ns) in enumerate(zip(frames, stamps, strict=True)):
        assert_frame(msgs, i, ns, expected(pts, lab, (30.0, 0.0), models, UnknownMode.FREE))
    # A second run finds the finished output and leaves it alone.
    before = (out / "metadata.yaml").stat().st_mtime_ns
    assert main(["bag", str(src), "--out", str(out), "--goal", "30,0", "--unknown", "free"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert (out / "metadata.yaml").stat().st_mtime_ns == before


def _decoded(path: Path) -> list[tuple]:
    """A replay's messages as comparable values (serialized bytes may differ in padding)."""
    rows = []
    for topic, t, msg in read_bag(path):
        if hasattr(msg, "info"):
            value = occupancy_grid_values(msg).tobytes()
        elif hasattr(msg, "poses"):
            value = path_points(msg).tobytes()
        else:
            value = bytes(msg.data)
        rows.append((topic, t, msg.header.frame_id, stamp_ns(msg.header), value))
    return rows


def test_an_interrupted_replay_resumes_and_matches_an_uninterrupted_one(
        tmp_path: Path, tiny_models: Models, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = scans(5)
    stamps = [2_000_000_000 + i * 100_000_000 for i in range(5)]
    src = write_bag(tmp_path / "in", frames, stamps)
    opts = ReplayOptions(goal=(30.0, 0.0), chunk_frames=2)
    reference = tmp_path / "reference.mcap"
    replay(src, reference, tiny_models, opts, progress=False)

    out = tmp_path / "out.mcap"
    real = bagmod.plan_frame
    calls = {"n": 0}

    def dies_on_the_fourth(*a: Any, **k: Any) -> FrameResult:
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(bagmod, "plan_frame", dies_on_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        replay(src, out, tiny_models, opts, progress=False)
    partial = tmp_path / ".out.mcap.partial"
    assert not out.exists(), "a half-written output must never appear"
    progress = (partial / "progress.json").read_text()
    assert '"frames": 2' in progress  # chunk 0 (frames 0, 1) finished; frame 2's chunk dropped
    assert sorted(p.name for p in partial.iterdir()) == ["chunk-000000", "progress.json"]

    # Other options over the partial output: refused, naming what differs.
    with pytest.raises(ValueError, match=r"other input or options \(options\.goal differ\)"):
        replay(src, out, tiny_models, ReplayOptions(goal=(20.0, 0.0), chunk_frames=2),
               progress=False)
    monkeypatch.setattr(bagmod, "plan_frame", real)
    s = replay(src, out, tiny_models, opts, progress=False)
    assert (s.frames, s.resumed_from) == (5, 2)
    assert not partial.exists()
    assert _decoded(out) == _decoded(reference)


def test_kitti_sequence_replay(tmp_path: Path, tiny_weights: Path, tiny_models: Models) -> None:
    seq = tmp_path / "sequences" / "00"
    frames = scans(3)
    for sub in ("velodyne", "labels"):
        (seq / sub).mkdir(parents=True)
    calib = nominal_kitti_calib()
    (seq / "calib.txt").write_text(format_calib_text(calib))
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in (0.0, 0.1037, 0.2075)))
    for i, (pts, lab) in enumerate(frames):
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
        lab.tofile(seq / "labels" / f"{i:06d}.label")
    out = tmp_path / "seq.mcap"
    rc = main(["bag", str(seq), "--out", str(out), "--goal", "30,0", "--weights",
               str(tiny_weights), "--no-segmenter", "--no-progress"])
    assert rc == 0
    msgs = by_topic(read_bag(out))
    assert len(msgs[OUT_TOPICS.map]) == 3
    for i, ((pts, lab), t) in enumerate(zip(frames, (0.0, 0.1037, 0.2075), strict=True)):
        want = expected(pts, lab, (30.0, 0.0), tiny_models, UnknownMode.INPAINT, calib)
        assert_frame(msgs, i, int(round(t * 1e9)), want)
    # The data set root with --seq reads the same sequence.
    out2 = tmp_path / "seq_by_name.mcap"
    assert main(["bag", str(tmp_path), "--seq", "0", "--out", str(out2), "--goal", "30,0",
                 "--weights", str(tiny_weights), "--no-segmenter", "--no-progress"]) == 0
    assert _decoded(out2) == _decoded(out)


@pytest.mark.skipif(not (ROOT / "weights" / "inpaint.pt").is_file(), reason="no shipped weights")
def test_shipped_weights_on_the_shipped_scan(tmp_path: Path) -> None:
    samples = ROOT / "service" / "samples"
    pts = np.fromfile(samples / "scan.bin", "<f4").reshape(-1, 4)
    lab = np.fromfile(samples / "scan.label", "<u4")
    src = write_bag(tmp_path / "in", [(pts, lab)] * 2, [7_000_000_000, 7_100_000_000],
                    goals=[(1, 30.0, 0.0)])
    models = load_models(ServiceSettings(segmenter=False))
    t0 = time.perf_counter()
    s = replay(src, tmp_path / "out.mcap", models, ReplayOptions(), progress=False)
    assert time.perf_counter() - t0 < 20
    assert s.frames == 2 and s.no_path == 0
    msgs = by_topic(read_bag(tmp_path / "out.mcap"))
    want = expected(pts, lab, (30.0, 0.0), models, UnknownMode.INPAINT)
    assert want.outcome.model is not None and want.outcome.model[0] != "tiny-random"
    for i, ns in enumerate((7_000_000_000, 7_100_000_000)):
        assert_frame(msgs, i, ns, want)


# -- errors ------------------------------------------------------------------------------------
def _cli_error(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "\n" not in err, "one line"
    return err


@pytest.mark.parametrize(
    ("make", "args", "match"),
    [
        (lambda p: write_bag(p, scans(1), [1], cloud_topic="/velodyne_points"), [],
         re.escape("no topic /points (sensor_msgs/msg/PointCloud2) for the cloud input "
                   "(--cloud-topic); the bag has: /velodyne_points (sensor_msgs/msg/PointCloud2)")),
        (lambda p: write_bag(p, scans(1), [1], cloud_type="geometry_msgs/msg/PoseStamped"), [],
         "topic /points is geometry_msgs/msg/PoseStamped, expected sensor_msgs/msg/PointCloud2"),
        (lambda p: write_bag(p, scans(1), [1]), ["--goal", ""],
         re.escape("no goal: pass --goal x,y, or record geometry_msgs/msg/PoseStamped on "
                   "/goal_pose")),
        (lambda p: write_bag(p, scans(1), [1]), ["--goal", "60,0"],
         r"--goal: goal \(60, 0\) m lies outside the grid"),
        (lambda p: write_bag(p, [(tiny_scan()[0], None)], [1_250_000_000]), ["--goal", "30,0"],
         r"frame 0 \(stamp 1.250 s\), /points: PointCloud2 has no 'label' field \(fields: x, y, "
         r"z, intensity\)"),
    ],
    ids=["missing-topic", "wrong-type", "no-goal", "goal-outside", "no-label-field"],
)
def test_bad_input_is_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture,
                                     make: Callable[[Path], Path], args: list[str],
                                     match: str) -> None:
    src = make(tmp_path / "in")
    argv = ["bag", str(src), "--out", str(tmp_path / "o.mcap"), "--unknown", "free",
            "--no-segmenter", "--no-progress", *args]
    if "" in argv:  # "--goal ''": no goal option at all
        i = argv.index("--goal")
        del argv[i: i + 2]
    err = _cli_error(capsys, argv)
    assert err.startswith("imagine bag: error: ")
    assert re.search(match, err), err
    assert not (tmp_path / "o.mcap").exists()


def test_source_that_is_neither_a_bag_nor_a_sequence(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    err = _cli_error(capsys, ["bag", str(tmp_path / "empty"), "--out", str(tmp_path / "o.mcap"),
                              "--goal", "30,0", "--unknown", "free", "--no-segmenter"])
    assert "neither a rosbag2" in err
    err = _cli_error(capsys, ["bag", str(tmp_path / "nope"), "--out", str(tmp_path / "o.mcap"),
                              "--goal", "30,0", "--unknown", "free", "--no-segmenter"])
    assert "no such file or folder" in err
    good = write_bag(tmp_path / "good", scans(1), [1])
    (tmp_path / "cut.mcap").write_bytes((good / "good.mcap").read_bytes()[:2000])
    err = _cli_error(capsys, ["bag", str(tmp_path / "cut.mcap"), "--out", str(tmp_path / "o.mcap"),
                              "--goal", "30,0", "--unknown", "free", "--no-segmenter"])
    assert "cut.mcap: not a readable rosbag2 (" in err
    shutil.rmtree(tmp_path / "empty")


def test_unlabelled_cloud_with_a_labels_image_and_camera_info(tmp_path: Path) -> None:
    """lidar_labels=image: points take the class of the labels-image pixel they project to."""
    from service.ros.messages import camera_info_msg, ids_to_image

    pts, _ = tiny_scan()
    calib = nominal_kitti_calib()
    size = kitti_image_size(calib.focal)
    labels = np.full((size[1], size[0]), 40, np.uint8)  # road everywhere ...
    labels[:, size[0] // 2:] = 50  # ... and building on the right half of the image
    stamp = 3_000_000_000
    src = tmp_path / "in"
    with Writer(src, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        topics = {"/points": "sensor_msgs/msg/PointCloud2",
                  "/stereo/left/labels": "sensor_msgs/msg/Image",
                  "/stereo/left/camera_info": "sensor_msgs/msg/CameraInfo"}
        conns = {t: w.add_connection(t, m, typestore=TS) for t, m in topics.items()}
        h = header_msg(KIT, stamp, "velodyne")
        msgs = {"/points": arrays_to_cloud(KIT, pts, None, h),
                "/stereo/left/labels": ids_to_image(KIT, labels, header_msg(KIT, stamp + 9_000,
                                                                            "cam2")),
                "/stereo/left/camera_info": camera_info_msg(KIT, calib.P2, size, h)}
        for t, m in msgs.items():
            w.write(conns[t], stamp, TS.serialize_cdr(m, topics[t]))
    out = tmp_path / "out.mcap"
    opts = ReplayOptions(decode=DecodeConfig(lidar_labels="image", ids="raw"), goal=(30.0, 0.0),
                         settings=PlanSettings(unknown=UnknownMode.FREE), panel=False)
    assert replay(src, out, Models(), opts, progress=False).frames == 1
    got = by_topic(read_bag(out))
    pixel = raw_to_train(labels.astype(np.uint32))
    inp = LidarInput(pts, None, None, pixel, calib_from_projections(calib.P2, None, calib.Tr),
                     size)
    want = plan_frame(inp, (30.0, 0.0), Models(), PlanSettings(unknown=UnknownMode.FREE))
    assert np.count_nonzero(want.observed == 100) > 100  # the right half became building
    assert np.count_nonzero(want.observed == 0) > 100
    assert_frame(got, 0, stamp, want)


def test_imagine_bag_needs_no_rclpy(tmp_path: Path) -> None:
    """In a fresh interpreter where rclpy and the generated message packages cannot be
    imported, the replay still works (rosbags alone)."""
    import subprocess
    import sys

    src = write_bag(tmp_path / "in", scans(1), [4_000_000_000])
    out = tmp_path / "out.mcap"
    code = (
        "import sys\n"
        "for m in ('rclpy', 'sensor_msgs', 'nav_msgs', 'geometry_msgs', 'std_msgs',"
        " 'builtin_interfaces'):\n"
        "    sys.modules[m] = None  # import raises ImportError\n"
        "from service.cli import main\n"
        f"rc = main(['bag', {str(src)!r}, '--out', {str(out)!r}, '--goal', '30,0',"
        " '--unknown', 'free', '--no-segmenter', '--no-progress'])\n"
        "assert 'rclpy' not in sys.modules or sys.modules['rclpy'] is None\n"
        "sys.exit(rc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert len(by_topic(read_bag(out))[OUT_TOPICS.map]) == 1
