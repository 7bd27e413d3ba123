"""Per-frame costs of the synthetic data generator, and the data set size they allow.

Measures, on one generated world (steady state, mid-drive, full accumulation window):
scans per second (ray cast + labels + writing .bin/.label), the reduction of a scan for
accumulation, voxel ground truth per second (accumulation + visibility + writing the four
files), stereo pairs per second (render both views + disparity + semantics + four PNGs) and the
world-truth BEV; bytes per file group; world generation. Then prints the time and disk
estimate of a data set (sequences x frames per sequence, ``--jobs`` processes).

Ray casting runs single-threaded (``nthreads=1``), as each of the ``--jobs 2`` worker
processes does on a 2-core machine. Timings are the median of ``--repeat`` runs; the table
gives CPU seconds (what a step costs when it has a core to itself: the estimate uses these,
one core per job) and wall seconds (inflated when other work shares the machine).

    nice -n 10 .venv/bin/python bench/synth.py --preset suburb --azimuth-steps 1024 2048
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.synth.lidar import LidarConfig, MeshScene, ray_directions, simulate_scan  # noqa: E402
from perception.synth.stereo import StereoConfig, kitti_calib, render_stereo  # noqa: E402
from perception.synth.voxels import VoxelGTConfig, to_world_scan, voxel_ground_truth, window_frames  # noqa: E402
from perception.synth.writer import (
    SynthConfig,
    _Paths,
    _write_png16,
    default_world,
    generate_sequence,
)  # noqa: E402


class Cost(float):
    """Seconds of one step: the float is the median CPU time, ``.wall`` the median wall time."""

    wall: float


def _timed(fn, repeat: int) -> tuple[Cost, object]:  # noqa: ANN001
    """Median CPU and wall seconds of ``fn()`` over ``repeat`` runs, and its last result."""
    times, cpu, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    cost = Cost(statistics.median(cpu))
    cost.wall = statistics.median(times)
    return cost, out


def _size(paths: list[Path]) -> int:
    return sum(p.stat().st_size for p in paths)


def bench(preset: str, azimuth_steps: list[int], repeat: int, frames: int, seed: int, end_to_end: int,
          sequences: int, jobs: int) -> None:  # fmt: skip
    from perception.io import (
        write_image,
        write_labels,
        write_scan,
        write_voxel_bits,
        write_voxel_labels,
    )
    from perception.render import render_bev, write_png

    base = SynthConfig(frames_per_sequence=frames, preset=preset, seed=seed)
    size_m = base.world_size_for()
    t0 = time.perf_counter()
    world = default_world(preset, seed, size_m)
    t_world = time.perf_counter() - t0  # wall: generation is single-threaded numpy/OpenCV
    speed = 8.0
    poses = world.drive(400, np.random.default_rng(seed), speed_mps=speed, dt=0.1)
    scene = MeshScene(world.mesh, nthreads=1)
    vcfg = VoxelGTConfig()
    v = 200  # a voxel frame in the middle: its window is full on both sides
    window = window_frames(poses[:, :3, 3], v, vcfg)
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    paths = _Paths(tmp)
    rows = []
    print(f"world: preset {preset}, {size_m:.0f} m, {world.mesh.n_triangles} triangles, "
          f"generated in {t_world:.1f} s; drive {speed} m/s; window {len(window)} scans")  # fmt: skip
    per_steps = {}
    for steps in azimuth_steps:
        lcfg = LidarConfig(azimuth_steps=steps)
        dirs = ray_directions(lcfg)
        t_scan, scan = _timed(
            lambda lcfg=lcfg, dirs=dirs: simulate_scan(
                scene, poses[v], lcfg, np.random.default_rng(0), dirs
            ),
            repeat,
        )
        sp = paths.scan(v)
        t_wscan, _ = _timed(
            lambda scan=scan, sp=sp: (
                write_scan(sp[0], scan.points),
                write_labels(sp[1], scan.labels),
            ),
            repeat,
        )
        b_scan = _size(sp)
        t_red, _ = _timed(
            lambda scan=scan: to_world_scan(scan.points, scan.labels, poses[v], vcfg), repeat
        )
        scans = {
            j: simulate_scan(scene, poses[j], lcfg, np.random.default_rng(j), dirs) for j in window
        }
        ws = [to_world_scan(scans[j].points, scans[j].labels, poses[j], vcfg) for j in window]
        t_vox, gt = _timed(
            lambda ws=ws, scans=scans: voxel_ground_truth(scans[v].points, poses[v], ws, vcfg),
            repeat,
        )
        vp = paths.voxels(v)

        def write_vox(gt=gt, vp=vp) -> None:  # noqa: ANN001
            write_voxel_bits(vp[0], gt.bin)
            write_voxel_labels(vp[1], gt.label)
            write_voxel_bits(vp[2], gt.invalid)
            write_voxel_bits(vp[3], gt.occluded)

        t_wvox, _ = _timed(write_vox, repeat)
        per_steps[steps] = dict(scan=t_scan + t_wscan + t_red, b_scan=b_scan, vox=t_vox + t_wvox, b_vox=_size(vp),
                                n_points=len(scan.points))  # fmt: skip
        rows += [
            (f"scan ({steps} az): cast + labels", t_scan, f"{len(scan.points)} points"),
            (f"scan ({steps} az): write .bin/.label", t_wscan, f"{b_scan / 1e6:.2f} MB"),
            (f"scan ({steps} az): reduce for accumulation", t_red, ""),
            (
                f"voxel GT ({steps} az): {len(window)} scans",
                t_vox,
                f"{int((gt.label > 0).sum())} occupied",
            ),
            (f"voxel GT ({steps} az): write 4 files", t_wvox, f"{_size(vp) / 1e6:.2f} MB"),
        ]
    cam = StereoConfig()
    calib = kitti_calib(cam)
    t_st, fr = _timed(
        lambda: render_stereo(scene, poses[v], cam, np.random.default_rng(0), calib), repeat
    )
    stp = paths.stereo(v)

    def write_st() -> None:
        write_image(stp[0], fr.left)
        write_image(stp[1], fr.right)
        _write_png16(stp[2], np.rint(fr.disparity * 256).astype(np.uint16))
        _write_png16(stp[3], fr.semantic)

    t_wst, _ = _timed(write_st, repeat)
    bp = paths.bev(v)

    def bev() -> None:
        from perception.atomic import atomic_save_npz

        classes = world.truth_bev(poses[v], base.bev_grid)
        atomic_save_npz(bp[0], classes=classes)
        write_png(bp[1], render_bev(classes))

    t_bev, _ = _timed(bev, repeat)
    rows += [
        ("stereo pair: render 2 views + GT", t_st, f"{cam.width}x{cam.height}"),
        ("stereo pair: write 4 PNGs", t_wst, f"{_size(stp) / 1e6:.2f} MB"),
        ("world-truth BEV + npz + png", t_bev, f"{_size(bp) / 1e6:.3f} MB"),
    ]
    print("\n| step | CPU s | per CPU second | wall s | note |\n|---|---|---|---|---|")
    for name, t, note in rows:
        print(f"| {name} | {t:.3f} | {1 / max(t, 1e-9):.1f} | {t.wall:.3f} | {note} |")

    every = vcfg.every
    n_pairs = sequences * (frames + every - 1) // every
    print(f"\nEstimate: {sequences} sequences x {frames} frames = {sequences * frames} scans, "
          f"{n_pairs} voxel frames (BEV pairs), stereo on voxel frames, --jobs {jobs}")  # fmt: skip
    print(
        "| azimuth steps | points/scan | s per pair (5 scans + voxels + stereo + BEV) | hours | GB |"
    )
    print("|---|---|---|---|---|")
    b_other = _size(stp) + _size(bp)
    t_other = t_st + t_wst + t_bev
    for steps, c in per_steps.items():
        pair_s = every * c["scan"] + c["vox"] + t_other
        total_s = (sequences * (t_world + frames / every * pair_s)) / jobs
        gb = (sequences * frames * c["b_scan"] + n_pairs * (c["b_vox"] + b_other)) / 1e9
        print(f"| {steps} | {c['n_points']} | {pair_s:.2f} | {total_s / 3600:.2f} | {gb:.1f} |")

    if end_to_end:
        cfg = dataclasses.replace(base, frames_per_sequence=end_to_end,
                                  lidar=LidarConfig(azimuth_steps=azimuth_steps[-1]))  # fmt: skip
        out = Path(tempfile.mkdtemp(prefix="bench_synth_e2e_"))
        rep = generate_sequence(out, 1, cfg, nthreads=1)
        gb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e9
        print(f"\nend to end (wall, shared machine): {end_to_end} frames ({cfg.lidar.azimuth_steps} az, preset {rep.preset}) in "
              f"{rep.seconds:.1f} s including world generation: {rep.seconds / end_to_end:.2f} s/frame, "
              f"{gb:.2f} GB; folder {out}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--preset", default="suburb", help="world preset (suburb, downtown, residential)"
    )
    ap.add_argument(
        "--azimuth-steps",
        type=int,
        nargs="+",
        default=[1024, 2048],
        help="lidar azimuth steps to compare",
    )
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing (median)")
    ap.add_argument(
        "--frames",
        type=int,
        default=SynthConfig().frames_per_sequence,
        help="frames per sequence for the estimate",
    )
    ap.add_argument("--sequences", type=int, default=11, help="sequences for the estimate")
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes for the estimate")
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument(
        "--end-to-end",
        type=int,
        default=0,
        help="also time generate_sequence over this many frames",
    )
    a = ap.parse_args()
    bench(a.preset, a.azimuth_steps, a.repeat, a.frames, a.seed, a.end_to_end, a.sequences, a.jobs)


if __name__ == "__main__":
    main()
