"""Benchmark the semantic BEV stages on a synthetic 120k-point scan and a voxel grid.

    .venv/bin/python bench/bev.py [--points 120000] [--repeats 50] [--seed 0]

The scan is spread like an HDL-64E sweep (360 deg, elevations +2..-24.8 deg, ground hits on a
1.73 m mount, walls and clutter), so about a fifth of it lands in the camera view as in
KITTI. Prints median and 90th-percentile milliseconds per stage.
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

from perception.bev import (  # noqa: E402
    DEFAULT_GRID,
    camera_fov_mask,
    hull_mask,
    points_to_bev,
    scan_to_bev,
    voxels_to_bev,
)
from perception.io import VOXEL_SHAPE, parse_calib_text  # noqa: E402

SEQ00_CALIB = """\
P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0
P1: 718.856 0 607.1928 -386.1448 0 718.856 185.2157 0 0 0 1 0
P2: 718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761
P3: 718.856 0 607.1928 -337.2877 0 718.856 185.2157 2.369057 0 0 1 0.004915215
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""
IMAGE_SIZE = (1241, 376)


def synthetic_scan(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) float32 points and (n,) uint8 train ids resembling a KITTI sweep."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(-24.8, 2.0, n))
    ground_r = 1.73 / np.tan(np.maximum(-el, 1e-3))
    wall_r = rng.uniform(5.0, 60.0, n)  # vertical structure at random range
    r = np.minimum(ground_r, wall_r)
    hit_ground = ground_r <= wall_r
    x = r * np.cos(az)
    y = r * np.sin(az)
    z = np.where(hit_ground, -1.73, r * np.tan(el)) + rng.normal(0, 0.02, n)
    pts = np.stack([x, y, z, rng.random(n)], axis=1).astype(np.float32)
    train = np.where(hit_ground, rng.choice([9, 11, 17], n), rng.choice([1, 13, 14, 15, 18], n))
    train[rng.random(n) < 0.05] = 0  # unlabelled / moving
    return pts, train.astype(np.uint8)


def synthetic_voxels(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    vox = np.zeros(VOXEL_SHAPE, np.uint16)
    vox[:, :, 1] = rng.choice([40, 48, 72], size=VOXEL_SHAPE[:2])
    cols = rng.random(VOXEL_SHAPE[:2]) < 0.15
    height = rng.integers(2, 32, VOXEL_SHAPE[:2])
    k = np.arange(VOXEL_SHAPE[2])
    tall = cols[:, :, None] & (k[None, None, :] >= 2) & (k[None, None, :] < height[:, :, None])
    vox[tall] = 50
    return vox


def timeit(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(t)), float(np.percentile(t, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--points", type=int, default=120_000, help="points in the synthetic scan")
    ap.add_argument("--repeats", type=int, default=50, help="timed runs per stage")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    args = ap.parse_args()

    calib = parse_calib_text(SEQ00_CALIB)
    pts, train = synthetic_scan(args.points, args.seed)
    vox = synthetic_voxels(args.seed)
    fov = camera_fov_mask(pts[:, :3], calib, IMAGE_SIZE)
    classes_all = points_to_bev(pts[:, :3], train, DEFAULT_GRID)
    bev = scan_to_bev(pts, train, calib, IMAGE_SIZE)

    rows = [
        ("camera_fov_mask", lambda: camera_fov_mask(pts[:, :3], calib, IMAGE_SIZE)),
        ("points_to_bev (all points, no view filter)", lambda: points_to_bev(pts[:, :3], train)),
        ("hull_mask", lambda: hull_mask(bev.classes)),
        (
            "scan_to_bev (view filter + grid + hull)",
            lambda: scan_to_bev(pts, train, calib, IMAGE_SIZE),
        ),
        (
            "voxels_to_bev (with view filter)",
            lambda: voxels_to_bev(vox, DEFAULT_GRID, calib, IMAGE_SIZE),
        ),
        ("voxels_to_bev (no view filter)", lambda: voxels_to_bev(vox, DEFAULT_GRID)),
    ]
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    print(
        f"scan: {len(pts)} points, {int(fov.sum())} in the camera view; BEV observed cells "
        f"{int((bev.classes > 0).sum())} (view) / {int((classes_all > 0).sum())} (all), "
        f"to inpaint {int(bev.mask.sum())}"
    )
    print(f"{'stage':<46} {'median ms':>10} {'p90 ms':>8}")
    for name, fn in rows:
        med, p90 = timeit(fn, args.repeats)
        print(f"{name:<46} {med:>10.2f} {p90:>8.2f}")


if __name__ == "__main__":
    main()
