"""Regenerate the service's shipped samples (deterministic for ``--seed``).

A small hand-built street (road, sidewalks, terrain, buildings with a gap, a side street,
parked cars, a fence, poles and trees) is ray cast by the project's own sensor simulators
(``perception.synth.lidar.simulate_scan``, ``perception.synth.stereo.render_stereo``), so the
files are in the real KITTI / SemanticKITTI formats:

    scan.bin, scan.label     one lidar scan, cropped to the camera's wedge (keeps it small)
    left.png, right.png      a rectified colour pair (1242 x 375, KITTI seq-03 rig)
    left_labels.png          16-bit raw SemanticKITTI ids of the left view (labels_format=kitti_raw)
    calib.txt                the rig's calibration (also the service's default)
    bev.png                  the scan's BEV in the method's colour convention

    .venv/bin/python -m service.samples.make_samples [--out service/samples] [--seed 0]

When the synthetic world generator is in use, samples can be taken from one of its frames
instead; this script keeps the service self-contained.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from perception.bev import scan_to_bev
from perception.io import write_calib, write_image, write_labels, write_scan
from perception.labels import raw_to_train
from perception.render import render_bev, write_png
from perception.synth.lidar import LidarConfig, LidarScan, MeshScene, simulate_scan
from perception.synth.mesh import SemanticMesh, box, cylinder, ellipsoid, flat_polygon
from perception.synth.stereo import StereoConfig, StereoFrame, kitti_calib, render_stereo

__all__ = ["build_scene", "sensor_pose", "make_scan", "make_stereo", "write_samples", "SAMPLES"]

SAMPLES = Path(__file__).resolve().parent
LIDAR_HEIGHT_M = 1.73

# Raw SemanticKITTI ids used by the scene.
ROAD, SIDEWALK, TERRAIN, BUILDING, FENCE, CAR, POLE, TRUNK, VEGETATION = (
    40, 48, 72, 50, 51, 10, 80, 71, 70
)  # fmt: skip


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def build_scene(seed: int = 0) -> SemanticMesh:
    """The sample street in world metres (= the velodyne frame of the sample pose, z = 0 road)."""
    rng = np.random.default_rng(seed)
    grey = (0.35, 0.35, 0.37)
    parts: list[SemanticMesh] = [
        flat_polygon(_rect(-20, 80, -4.0, 4.0), 0.0, ROAD, albedo=grey),
        flat_polygon(_rect(24, 32, 4.0, 40.0), 0.0, ROAD, albedo=grey),  # side street, left
        flat_polygon(_rect(-20, 24, 4.0, 7.0), 0.02, SIDEWALK, albedo=(0.6, 0.6, 0.6)),
        flat_polygon(_rect(32, 80, 4.0, 7.0), 0.02, SIDEWALK, albedo=(0.6, 0.6, 0.6)),
        flat_polygon(_rect(-20, 80, -7.0, -4.0), 0.02, SIDEWALK, albedo=(0.6, 0.6, 0.6)),
        flat_polygon(_rect(-20, 80, -40.0, -7.0), 0.0, TERRAIN, albedo=(0.35, 0.5, 0.2)),
        flat_polygon(_rect(-20, 24, 7.0, 40.0), 0.0, TERRAIN, albedo=(0.35, 0.5, 0.2)),
        flat_polygon(_rect(32, 80, 7.0, 40.0), 0.0, TERRAIN, albedo=(0.35, 0.5, 0.2)),
    ]
    # Buildings on the left, broken by the side street.
    for x0, x1 in ((-10.0, 8.0), (10.0, 22.0), (34.0, 48.0), (50.0, 70.0)):
        height = float(rng.uniform(6.0, 12.0))
        parts.append(box(((x0 + x1) / 2, 12.0, height / 2), (x1 - x0, 8.0, height), 0.0,
                         BUILDING, albedo=tuple(rng.uniform(0.4, 0.8, 3))))  # fmt: skip
    # A fence and trees on the right, behind the sidewalk.
    parts.append(box((30.0, -9.0, 0.75), (60.0, 0.1, 1.5), 0.0, FENCE, albedo=(0.55, 0.4, 0.3)))
    for k, x in enumerate(np.arange(4.0, 60.0, 9.0)):
        parts.append(cylinder((x, -6.2), 0.0, 3.0, 0.18, TRUNK, instance=k + 1,
                              albedo=(0.35, 0.25, 0.15)))  # fmt: skip
        parts.append(ellipsoid((x, -6.2, 4.0), (2.0, 2.0, 1.6), VEGETATION, instance=k + 1,
                               albedo=(0.2, 0.45, 0.15), roughness=0.1, rng=rng))  # fmt: skip
    # Parked cars on both sides and poles along the left kerb.
    for k, (x, y) in enumerate(((9.0, -2.8), (15.5, -2.8), (38.0, 2.8), (20.0, 2.8))):
        parts.append(box((x, y, 0.75), (4.2, 1.8, 1.5), float(rng.uniform(-0.05, 0.05)), CAR,
                         instance=20 + k, albedo=tuple(rng.uniform(0.1, 0.9, 3))))  # fmt: skip
    for x in (6.0, 18.0, 36.0, 46.0):
        parts.append(cylinder((x, 4.4), 0.0, 5.0, 0.12, POLE, albedo=(0.6, 0.6, 0.6)))
    return SemanticMesh.concat(parts)


def sensor_pose() -> np.ndarray:
    """(4, 4) velodyne -> world: the lidar 1.73 m above the road at the origin, facing +x."""
    pose = np.eye(4)
    pose[2, 3] = LIDAR_HEIGHT_M
    return pose


def make_scan(scene: MeshScene, seed: int = 0) -> LidarScan:
    """One full 360-degree HDL-64E-like scan, velodyne frame."""
    return simulate_scan(scene, sensor_pose(), LidarConfig(), np.random.default_rng(seed))


def make_stereo(scene: MeshScene, seed: int = 0) -> StereoFrame:
    """The rectified colour pair of the KITTI-like rig at the sample pose."""
    return render_stereo(scene, sensor_pose(), StereoConfig(), np.random.default_rng(seed))


def _crop_to_wedge(scan: LidarScan, margin_deg: float = 10.0) -> LidarScan:
    """Keep points within the camera's horizontal field of view (plus a margin)."""
    half = np.rad2deg(np.arctan2(StereoConfig().width / 2, StereoConfig().fx)) + margin_deg
    az = np.rad2deg(np.arctan2(scan.points[:, 1], scan.points[:, 0]))
    keep = np.abs(az) <= half
    return LidarScan(scan.points[keep], scan.labels[keep], scan.beam[keep])


def write_samples(out: Path, seed: int = 0) -> list[Path]:
    """Write every sample file into ``out`` -> the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    scene = MeshScene(build_scene(seed))
    calib = kitti_calib(StereoConfig())
    scan = _crop_to_wedge(make_scan(scene, seed))
    frame = make_stereo(scene, seed)
    files = {
        name: out / name
        for name in (
            "scan.bin", "scan.label", "left.png", "right.png", "left_labels.png", "calib.txt",
            "bev.png",
        )
    }  # fmt: skip
    write_scan(files["scan.bin"], scan.points)
    write_labels(files["scan.label"], scan.labels)
    write_image(files["left.png"], frame.left)
    write_image(files["right.png"], frame.right)
    write_png(files["left_labels.png"], frame.semantic.astype(np.uint16))
    write_calib(files["calib.txt"], calib)
    bev = scan_to_bev(scan.points, raw_to_train(scan.labels), calib, StereoConfig().image_size)
    write_png(files["bev.png"], render_bev(bev.classes, bev.mask))
    return list(files.values())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=SAMPLES, help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene and the sensors")
    args = parser.parse_args(argv)
    for path in write_samples(args.out, args.seed):
        print(f"{path}  {path.stat().st_size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
