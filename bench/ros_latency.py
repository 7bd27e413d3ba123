"""ROS 2 latency: PointCloud2 in -> completed OccupancyGrid out, beside HTTP POST /plan.

Both paths plan the shipped lidar sample (``service/samples/scan.bin`` + ``scan.label``: 32,645
points) with the shipped weights, goal (30, 0), one torch thread, in one run:

* ROS: an ``imagine ros`` node (``service.ros.node.ImagineNode``) and a peer node in one rclpy
  context on loopback (Fast DDS, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), one
  SingleThreadedExecutor thread; the peer publishes the cloud (reliable QoS) and waits for the
  node's ``imagine/map``; latency = publish -> receipt, one frame at a time.
* HTTP: ``imagine serve`` in a subprocess on 127.0.0.1, one client posting the same scan and
  labels sequentially; latency = client wall time per request.

Target (issue #17): ROS p50 <= HTTP lidar p50 + 50 ms.

    .venv/bin/python bench/ros_latency.py [--frames 30] [--warmup 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

SAMPLES = ROOT / "service" / "samples"
GOAL = (30.0, 0.0)


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def ros_latencies(frames: int, warmup: int) -> list[float]:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="ros-log-"))
    import torch

    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import rclpy
        from nav_msgs.msg import OccupancyGrid
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        from perception.io import read_labels, read_scan
        from service.models import load_models, warm_up
        from service.ros.messages import arrays_to_cloud, header_msg, rclpy_kit, stamp_ns
        from service.ros.node import ImagineNode
        from service.settings import ServiceSettings

    from perception.grid import DEFAULT_GRID

    models = load_models(ServiceSettings(segmenter=False, warmup=False))
    warm_up(models, DEFAULT_GRID)
    pts = read_scan(SAMPLES / "scan.bin")
    lab = read_labels(SAMPLES / "scan.label", len(pts))
    kit = rclpy_kit()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    params = [Parameter("qos.sensor.reliability", value="reliable"),
              Parameter("goal", value=f"{GOAL[0]},{GOAL[1]}")]
    node = ImagineNode(models, context=ctx, parameter_overrides=params)
    peer = Node("bench_peer", context=ctx)
    got: dict[int, float] = {}
    cond = threading.Condition()

    def on_map(msg: OccupancyGrid) -> None:
        with cond:
            got[stamp_ns(msg.header)] = time.perf_counter()
            cond.notify_all()

    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    peer.create_subscription(OccupancyGrid, "imagine/map", on_map, qos)
    pub = peer.create_publisher(PointCloud2, "points", qos)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    executor.add_node(peer)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() == 0 or peer.count_publishers("imagine/map") == 0:
        if time.monotonic() > deadline:
            raise SystemExit("the node did not come up")
        time.sleep(0.05)
    time.sleep(0.5)  # let discovery settle both ways
    lat = []
    try:
        for i in range(warmup + frames):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            msg = arrays_to_cloud(kit, pts, lab, header_msg(kit, stamp, "velodyne"))
            t0 = time.perf_counter()
            pub.publish(msg)
            with cond:
                if not cond.wait_for(lambda s=stamp: s in got, timeout=60):
                    raise SystemExit(f"no map for frame {i}: {list(node.warnings)}")
            if i >= warmup:
                lat.append(got[stamp] - t0)
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()
        rclpy.shutdown(context=ctx)
    return lat


def http_latencies(frames: int, warmup: int) -> list[float]:
    import httpx

    from bench._serve import running_service

    args = ["--workers", "1", "--torch-threads", "1", "--no-segmenter", "--log-level",
            "warning", "--no-access-log"]
    files = {"scan": ("scan.bin", (SAMPLES / "scan.bin").read_bytes(), "application/octet-stream"),
             "labels": ("scan.label", (SAMPLES / "scan.label").read_bytes(),
                        "application/octet-stream")}
    data = {"goal": f"{GOAL[0]},{GOAL[1]}"}
    lat = []
    with running_service(args) as url, httpx.Client(base_url=url, timeout=120) as http:
        for i in range(warmup + frames):
            t0 = time.perf_counter()
            r = http.post("/plan", files=files, data=data)
            dt = time.perf_counter() - t0
            if r.status_code != 200:
                raise SystemExit(f"POST /plan failed: {r.status_code} {r.text[:200]}")
            if i >= warmup:
                lat.append(dt)
    return lat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    # HTTP before and after ROS (half the requests each), so load from other processes that
    # changes during the run hits both alike.
    half = max(1, args.frames // 2)
    http, ros = [], []
    http += http_latencies(half, args.warmup)
    ros += ros_latencies(args.frames, args.warmup)
    http += http_latencies(args.frames - half, args.warmup)
    print(f"{len(ros)} ROS frames, {len(http)} HTTP requests (shipped lidar sample, shipped "
          f"weights, 1 torch thread); load average {os.getloadavg()[0]:.2f}\n")
    print("| path | p50 ms | p90 ms |")
    print("|---|---:|---:|")
    print(f"| HTTP POST /plan (lidar) | {_pct(http, 50):.1f} | {_pct(http, 90):.1f} |")
    print(f"| ROS PointCloud2 -> OccupancyGrid | {_pct(ros, 50):.1f} | {_pct(ros, 90):.1f} |")
    diff = _pct(ros, 50) - _pct(http, 50)
    print(f"\nROS p50 - HTTP p50 = {diff:+.1f} ms (target <= +50 ms: "
          f"{'met' if diff <= 50 else 'missed'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
