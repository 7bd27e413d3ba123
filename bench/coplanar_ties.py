"""What settling coplanar ties costs and changes (``perception.synth.coplanar``).

For the world of one sequence: builds the tie table, then per frame (evenly spread over the
drive) casts the lidar turn and both camera views' pixel rays once with Embree alone and once
settled, and casts them again on the same mesh with its triangles reversed (another BVH).
Prints the table build time, the cast time with and without settling (median CPU seconds per
frame, one ray-caster thread), the share of rays on flagged triangles, and the rays whose
label (class, instance, albedo), normal or hit distance differs between the two BVHs, raw and
settled.

    nice -n 10 .venv/bin/python bench/coplanar_ties.py --sequence 10 --preset suburb --frames 12
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.synth.lidar import MeshScene, ray_directions, transform_points  # noqa: E402
from perception.synth.stereo import _pixel_rays_cached, kitti_calib  # noqa: E402
from perception.synth.writer import SynthConfig, sequence_world  # noqa: E402


@dataclasses.dataclass(frozen=True)
class _Mesh:
    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_instance: np.ndarray
    tri_albedo: np.ndarray


def _cpu(fn):  # noqa: ANN001, ANN202
    t = time.process_time()
    out = fn()
    return out, time.process_time() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=int, default=10)
    ap.add_argument("--preset", default="suburb")
    ap.add_argument("--frames", type=int, default=12, help="frames measured along the drive")
    args = ap.parse_args()
    cfg = SynthConfig(preset=args.preset)
    world, poses = sequence_world(cfg, args.sequence)
    m = world.mesh
    rev = np.arange(len(m.triangles))[::-1].copy()
    other = _Mesh(np.asarray(m.vertices), np.asarray(m.triangles)[rev],
                  np.asarray(m.tri_class)[rev], np.asarray(m.tri_instance)[rev],
                  np.asarray(m.tri_albedo)[rev])  # fmt: skip
    (a, build_s) = _cpu(lambda: MeshScene(m, nthreads=1))
    b = MeshScene(other, nthreads=1)
    lidar = ray_directions(cfg.lidar)
    pixels = _pixel_rays_cached(cfg.camera)
    calib = kitti_calib(cfg.camera)
    key = np.unique(np.column_stack([a.tri_class, a.tri_instance, a.tri_albedo]), axis=0,
                    return_inverse=True)[1].reshape(-1)  # fmt: skip
    rows: dict[str, dict[str, list[float]]] = {}
    for f in np.linspace(0, len(poses) - 1, args.frames).astype(int):
        pose = poses[f]
        cam = pose @ np.linalg.inv(calib.Tr4)
        for kind, origin, d in (
            ("lidar turn", pose[:3, 3], transform_points(lidar, pose[:3, :3])),
            ("camera view", cam[:3, 3], transform_points(pixels, cam[:3, :3])),
        ):
            o = np.broadcast_to(np.asarray(origin, np.float32), d.shape)
            r = rows.setdefault(kind, {k: [] for k in ("raw", "settled", "flag", "d_raw", "d")})
            ties = a.ties
            a.ties = dataclasses.replace(ties, flagged=np.zeros_like(ties.flagged),
                                         axis=np.full_like(ties.axis, -1))  # fmt: skip
            (raw_a, t_raw) = _cpu(lambda o=o, d=d: a.cast(o, d))
            a.ties = ties
            (set_a, t_set) = _cpu(lambda o=o, d=d: a.cast(o, d))
            b_ties = b.ties
            b.ties = dataclasses.replace(b_ties, flagged=np.zeros_like(b_ties.flagged),
                                         axis=np.full_like(b_ties.axis, -1))  # fmt: skip
            raw_b = b.cast(o, d)
            b.ties = b_ties
            set_b = b.cast(o, d)

            def label(p: np.ndarray, perm: np.ndarray | None) -> np.ndarray:
                tri = np.maximum(p, 0) if perm is None else rev[np.maximum(p, 0)]
                return np.where(p >= 0, key[tri], -1)

            hit = raw_a[1] >= 0
            r["raw"].append(t_raw)
            r["settled"].append(t_set)
            r["flag"].append(float(a.ties.flagged[raw_a[1][hit]].mean()))
            def differ(x: tuple, y: tuple) -> float:
                lab = label(x[1], None) != label(y[1], rev)
                return float((lab | (x[2] != y[2]).any(axis=1) | (x[0] != y[0])).sum())

            r["d_raw"].append(differ(raw_a, raw_b))
            r["d"].append(differ(set_a, set_b))
    n_flag = int(a.ties.flagged.sum())
    print(f"world {args.preset} sequence {args.sequence}: {len(m.triangles)} triangles, "
          f"{n_flag} with coplanar neighbours of other attributes; tie table built in "
          f"{build_s:.2f} CPU-s (with the scene)")  # fmt: skip
    print("| rays | Embree alone (s) | settled (s) | rays on flagged triangles | rays differing "
          "between 2 BVHs, raw | settled |")
    print("|---|---:|---:|---:|---:|---:|")
    for kind, r in rows.items():
        print(f"| {kind} | {statistics.median(r['raw']):.3f} | "
              f"{statistics.median(r['settled']):.3f} | {100 * statistics.mean(r['flag']):.1f}% | "
              f"{int(sum(r['d_raw']))} | {int(sum(r['d']))} |")  # fmt: skip


if __name__ == "__main__":
    main()
