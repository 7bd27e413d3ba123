"""Benchmark geometry-first obstacles (perception/geometry.py) per frame; prints Markdown.

    .venv/bin/python bench/geometry.py [--lidar-points 120000] [--stereo-points 300000]
        [--repeats 10] [--seed 0] [--data data/synth2 --sequence 10 --frame 0]

Clouds are generated here: a lidar-like 360-degree sweep (HDL-64E elevations, 1.73 m mount,
ground on a 3 % grade with a 15 cm kerb, boxes for cars and walls, 5 % unlabelled) and a
stereo-like dense cloud (the camera's +-40 degree view, range noise growing with the square
of the range as a disparity error does, 2 % scattered outliers). With ``--data`` a scan of the
synthetic SemanticKITTI layout is timed as well. Each row is the median over ``--repeats``
runs after one warm-up, in milliseconds per frame.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.bev import points_to_bev  # noqa: E402
from perception.geometry import (  # noqa: E402
    STEREO_GEOMETRY,
    GeometryConfig,
    apply_geometry,
    clean_points,
    combine_with_classes,
    estimate_ground,
    geometric_state,
    height_above_ground,
)
from perception.grid import DEFAULT_GRID  # noqa: E402
from perception.labels import raw_to_train  # noqa: E402

MOUNT = 1.73  # lidar height above the road, metres


def _ground_z(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return -MOUNT + 0.03 * x + np.where(y > 6.0, 0.15, 0.0)


def _hit(az: np.ndarray, el: np.ndarray, rng: np.random.Generator
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays from the sensor -> (x, y, z) of the first hit on the ground or on an obstacle
    at a random range, and whether the ray hit the ground."""
    # The ground range of a downward ray (flat approximation; the grade shifts z below).
    ground_r = MOUNT / np.tan(np.maximum(-el, 1e-3))
    wall_r = rng.uniform(4.0, 60.0, az.size)
    hit_ground = ground_r <= wall_r
    r = np.minimum(ground_r, wall_r)
    x, y = r * np.cos(az), r * np.sin(az)
    z = np.where(hit_ground, _ground_z(x, y), -MOUNT + rng.uniform(0.0, 3.0, az.size))
    return np.stack([x, y, z], 1), r, hit_ground


def lidar_cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 metres and (n,) uint8 train ids resembling a KITTI sweep."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(-24.8, 2.0, n))
    xyz, _, ground = _hit(az, el, rng)
    xyz += rng.normal(0, 0.02, xyz.shape)
    train = np.where(ground, rng.choice([9, 11, 17], n), rng.choice([1, 13, 14, 15, 18], n))
    train[rng.random(n) < 0.05] = 0
    return xyz.astype(np.float32), train.astype(np.uint8)


def stereo_cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 metres and (n,) uint8 train ids resembling a dense stereo cloud <= 35 m."""
    rng = np.random.default_rng(seed)
    az = np.deg2rad(rng.uniform(-40.0, 40.0, n))
    el = np.deg2rad(rng.uniform(-13.0, 13.0, n))
    xyz, r, ground = _hit(az, el, rng)
    # Disparity noise of ~0.3 px on a 0.54 m, 720 px rig: sigma_r = r^2 / (f b) * 0.3.
    xyz *= (1.0 + rng.normal(0, 1, n) * r * 0.3 / (720 * 0.54))[:, None]
    far = r > 35.0
    xyz[far] *= (35.0 / r[far])[:, None]  # the pipeline's 35 m depth cap
    stray = rng.random(n) < 0.02
    xyz[stray] += rng.normal(0, 2.0, (int(stray.sum()), 3))
    train = np.where(ground, rng.choice([9, 11, 17], n), rng.choice([1, 13, 14, 15, 18], n))
    return xyz.astype(np.float32), train.astype(np.uint8)


def synth_scan(root: Path, sequence: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    seq = root / "sequences" / sequence
    pts = np.fromfile(seq / "velodyne" / f"{frame:06d}.bin", np.float32).reshape(-1, 4)
    raw = np.fromfile(seq / "labels" / f"{frame:06d}.label", np.uint32)
    return pts[:, :3].copy(), raw_to_train(raw)


def timeit(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(t))


def lidar_rows(name: str, xyz: np.ndarray, train: np.ndarray, cfg: GeometryConfig,
               repeats: int) -> list[tuple[str, str, float]]:
    keep = train > 0  # the pipeline gives geometry the labelled points only
    xyz, train = xyz[keep], train[keep]
    classes = points_to_bev(xyz, train)
    ground = estimate_ground(xyz, DEFAULT_GRID, cfg)
    h = height_above_ground(xyz, ground)
    state = geometric_state(xyz, h, DEFAULT_GRID, cfg)
    res = apply_geometry(xyz, train, classes, DEFAULT_GRID, cfg)
    label = (f"{name} ({len(xyz):,} pts; {int(ground.fitted.sum())}/{ground.fitted.size} tiles "
             f"fitted; conflicts {res.conflicts.obstacle_to_free} / "
             f"{res.conflicts.free_to_obstacle})")
    return [
        (label, "ground estimation (`estimate_ground`)",
         timeit(lambda: estimate_ground(xyz, DEFAULT_GRID, cfg), repeats)),
        (label, "heights + cell decision", timeit(
            lambda: geometric_state(xyz, height_above_ground(xyz, ground), DEFAULT_GRID, cfg),
            repeats)),
        (label, "combination with classes", timeit(
            lambda: combine_with_classes(classes, state, xyz, train, h, DEFAULT_GRID, cfg),
            repeats)),
        (label, "**all (`apply_geometry`)**",
         timeit(lambda: apply_geometry(xyz, train, classes, DEFAULT_GRID, cfg), repeats)),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lidar-points", type=int, default=120_000)
    ap.add_argument("--stereo-points", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=None, help="SemanticKITTI-layout root")
    ap.add_argument("--sequence", default="10")
    ap.add_argument("--frame", type=int, default=0)
    args = ap.parse_args()

    rows = lidar_rows("lidar-like sweep", *lidar_cloud(args.lidar_points, args.seed),
                      GeometryConfig(), args.repeats)
    if args.data is not None:
        rows += lidar_rows(f"synthetic scan {args.sequence}/{args.frame:06d}",
                           *synth_scan(args.data, args.sequence, args.frame), GeometryConfig(),
                           args.repeats)
    s_xyz, s_train = stereo_cloud(args.stereo_points, args.seed)
    c_xyz, c_train = clean_points(s_xyz, s_train, STEREO_GEOMETRY)
    label = f"stereo-like dense ({len(s_xyz):,} pts -> {len(c_xyz):,} cleaned)"
    off = GeometryConfig(voxel_size_m=STEREO_GEOMETRY.voxel_size_m, outlier_neighbors=0)
    rows.append((label, "voxel down-sampling 0.1 m",
                 timeit(lambda: clean_points(s_xyz, s_train, off), args.repeats)))
    rows.append((label, "voxel + statistical outlier removal (`clean_points`)",
                 timeit(lambda: clean_points(s_xyz, s_train, STEREO_GEOMETRY), args.repeats)))
    cls = points_to_bev(c_xyz, c_train)
    rows.append((label, "`apply_geometry` on the cleaned cloud", timeit(
        lambda: apply_geometry(c_xyz, c_train, cls, DEFAULT_GRID, STEREO_GEOMETRY),
        args.repeats)))

    def whole() -> None:
        x, t = clean_points(s_xyz, s_train, STEREO_GEOMETRY)
        apply_geometry(x, t, points_to_bev(x, t), DEFAULT_GRID, STEREO_GEOMETRY)

    rows.append((label, "**all (clean + BEV + geometry)**", timeit(whole, args.repeats)))

    print(f"machine: {platform.machine()}, python {platform.python_version()}, "
          f"repeats {args.repeats}\n")
    print("| cloud | stage | ms / frame (median) |")
    print("|---|---|---:|")
    for cloud, stage, ms in rows:
        print(f"| {cloud} | {stage} | {ms:.1f} |")


if __name__ == "__main__":
    main()
