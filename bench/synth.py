"""Synthetic data generator: per-frame costs and data set size (``costs``), and statistics,
previews and the class chart of a generated sample (``stats``).

``costs`` measures, per world preset, on one generated world at a mid-drive frame with a full
accumulation window: scans per second (ray cast + labels; writing .bin/.label; reducing a scan
for accumulation), voxel ground truth per second (accumulation + visibility; writing the four
files), stereo pairs per second (render both views + disparity + semantics; four PNGs), the
world-truth BEV, bytes per file group and world generation; then the time and disk estimate
of a data set (sequences x frames, ``--jobs`` processes, presets as ``mixed`` assigns them).
Ray casting runs single-threaded (``nthreads=1``), as each worker of ``imagine synth --jobs 2``
does on a 2-core machine. The table gives median CPU seconds (the cost with a core to
itself; the estimate uses these) and median wall seconds (inflated when other work shares
the machine).

``stats`` reads a generated sample (``imagine synth --out DIR ...``) and prints the single-scan
BEV occlusion statistics (share of the convex hull unobserved, ``perception.bev.scan_to_bev``,
camera view) per preset, writes a preview PNG per sequence and the class distribution chart.

    nice -n 10 .venv/bin/python bench/synth.py costs --azimuth-steps 1024 2048
    nice -n 10 .venv/bin/python bench/synth.py stats --data out/synth_sample --img docs/img
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.atomic import atomic_save_npz  # noqa: E402
from perception.io import (  # noqa: E402
    write_image,
    write_labels,
    write_scan,
    write_voxel_bits,
    write_voxel_labels,
)
from perception.render import render_bev, write_png  # noqa: E402
from perception.synth.lidar import LidarConfig, MeshScene, ray_directions, simulate_scan  # noqa: E402
from perception.synth.stereo import (  # noqa: E402
    StereoConfig,
    disparity_to_png16,
    kitti_calib,
    render_stereo,
)
from perception.synth.voxels import (  # noqa: E402
    VoxelGTConfig,
    to_world_scan,
    voxel_ground_truth,
    window_frames,
)
from perception.synth.writer import (  # noqa: E402
    PRESET_NAMES,
    SynthConfig,
    _Paths,
    _write_png16,
    default_world,
    preset_for_sequence,
    read_manifest,
    sequence_rng,
    sequence_world,
)


def _timed(fn: Callable[[], object], repeat: int) -> tuple[float, float, object]:
    """(median CPU s, median wall s, last result) of ``fn()`` over ``repeat`` runs."""
    cpu, wall, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(cpu), statistics.median(wall), out


def _size(paths: list[Path]) -> int:
    return sum(p.stat().st_size for p in paths)


def costs_for_preset(
    preset: str, steps_list: list[int], repeat: int, seed: int, size_m: float
) -> dict:
    """Per-step costs on one world of ``preset``; returns a dict used by the estimate."""
    c0, t0 = time.process_time(), time.perf_counter()
    world = default_world(preset, seed, size_m)
    world_cpu, world_wall = time.process_time() - c0, time.perf_counter() - t0
    poses = world.drive(400, np.random.default_rng(seed), speed_mps=8.0, dt=0.1)
    scene = MeshScene(world.mesh, nthreads=1)
    vcfg = VoxelGTConfig()
    v = 200  # mid-drive: the window is full on both sides
    window = window_frames(poses[:, :3, 3], v, vcfg)
    paths = _Paths(Path(tempfile.mkdtemp(prefix="bench_synth_")))
    rows: list[tuple[str, float, float, str]] = []
    res = {"world_cpu": world_cpu, "steps": {}}
    print(
        f"\n### {preset}: {size_m:.0f} m world, {world.mesh.n_triangles} triangles, "
        f"generated in {world_cpu:.1f} s CPU ({world_wall:.1f} s wall); window {len(window)} scans"
    )
    for steps in steps_list:
        lcfg = LidarConfig(azimuth_steps=steps)
        dirs = ray_directions(lcfg)

        def cast(lcfg: LidarConfig = lcfg, dirs: np.ndarray = dirs) -> object:
            return simulate_scan(scene, poses[v], lcfg, np.random.default_rng(0), dirs)

        c_scan, w_scan, scan = _timed(cast, repeat)
        sp = paths.scan(v)
        c_ws, w_ws, _ = _timed(lambda scan=scan, sp=sp: (write_scan(sp[0], scan.points), write_labels(sp[1], scan.labels)), repeat)  # fmt: skip
        c_red, w_red, _ = _timed(lambda scan=scan: to_world_scan(scan.points, scan.labels, poses[v], vcfg), repeat)  # fmt: skip
        scans = {
            j: simulate_scan(scene, poses[j], lcfg, np.random.default_rng(j), dirs) for j in window
        }
        points = [len(s.points) for s in scans.values()]
        ws = [to_world_scan(scans[j].points, scans[j].labels, poses[j], vcfg) for j in window]
        c_vox, w_vox, gt = _timed(lambda ws=ws, scans=scans: voxel_ground_truth(scans[v].points, poses[v], ws, vcfg), repeat)  # fmt: skip
        vp = paths.voxels(v)

        def write_vox(gt=gt, vp=vp) -> None:  # noqa: ANN001
            write_voxel_bits(vp[0], gt.bin)
            write_voxel_labels(vp[1], gt.label)
            write_voxel_bits(vp[2], gt.invalid)
            write_voxel_bits(vp[3], gt.occluded)

        c_wv, w_wv, _ = _timed(write_vox, repeat)
        mean_pts = float(np.mean(points))
        b_scan = 16 * mean_pts + 4 * mean_pts  # .bin + .label bytes of a mean scan
        res["steps"][steps] = {"scan": c_scan + c_ws + c_red, "vox": c_vox + c_wv, "b_scan": b_scan,
                               "b_vox": _size(vp), "points": mean_pts}  # fmt: skip
        rows += [
            (f"scan {steps} az: cast + labels", c_scan, w_scan, f"{mean_pts:.0f} points (window mean)"),
            (f"scan {steps} az: write .bin + .label", c_ws, w_ws, f"{b_scan / 1e6:.2f} MB"),
            (f"scan {steps} az: reduce for accumulation", c_red, w_red, ""),
            (f"voxel GT {steps} az: accumulate + visibility", c_vox, w_vox, f"{int((gt.label > 0).sum())} occupied voxels"),
            (f"voxel GT {steps} az: write 4 files", c_wv, w_wv, f"{_size(vp) / 1e6:.2f} MB"),
        ]  # fmt: skip
    cam = StereoConfig()
    calib = kitti_calib(cam)
    c_st, w_st, fr = _timed(
        lambda: render_stereo(scene, poses[v], cam, np.random.default_rng(0), calib), repeat
    )
    stp = paths.stereo(v)

    def write_st() -> None:
        write_image(stp[0], fr.left)
        write_image(stp[1], fr.right)
        _write_png16(stp[2], disparity_to_png16(fr.disparity))
        _write_png16(stp[3], fr.semantic)

    c_wst, w_wst, _ = _timed(write_st, repeat)
    bp = paths.bev(v)

    def bev() -> None:
        classes = world.truth_bev(poses[v], SynthConfig().bev_grid)
        atomic_save_npz(bp[0], classes=classes)
        write_png(bp[1], render_bev(classes))

    c_bev, w_bev, _ = _timed(bev, repeat)
    rows += [
        ("stereo pair: render 2 views + disparity + semantics", c_st, w_st, f"{cam.width}x{cam.height}"),
        ("stereo pair: write 4 PNGs", c_wst, w_wst, f"{_size(stp) / 1e6:.2f} MB"),
        ("world-truth BEV: sample + npz + png", c_bev, w_bev, f"{_size(bp) / 1e3:.0f} kB"),
    ]  # fmt: skip
    res["other"] = c_st + c_wst + c_bev
    res["b_other"] = _size(stp) + _size(bp)
    print("\n| step | CPU s | per CPU second | wall s | note |\n|---|---|---|---|---|")
    for name, c, w, note in rows:
        print(f"| {name} | {c:.3f} | {1 / max(c, 1e-9):.1f} | {w:.3f} | {note} |")
    return res


def run_costs(a: argparse.Namespace) -> None:
    size_m = SynthConfig(frames_per_sequence=a.frames).world_size_for()
    per_preset = {
        p: costs_for_preset(p, a.azimuth_steps, a.repeat, a.seed, size_m) for p in a.presets
    }
    seqs = list(range(a.sequences))
    presets = [preset_for_sequence(s, "mixed") for s in seqs]
    presets = [p if p in per_preset else next(iter(per_preset)) for p in presets]
    every = VoxelGTConfig().every
    pairs_per_seq = (a.frames + every - 1) // every
    rounds = -(-len(seqs) // a.jobs)  # sequences are equally long: ceil(n / jobs) rounds
    print(
        f"\n### Estimate: sequences 00-{len(seqs) - 1:02d} x {a.frames} frames = "
        f"{len(seqs) * a.frames} scans, {len(seqs) * pairs_per_seq} voxel frames (BEV pairs), "
        f"stereo on voxel frames, --jobs {a.jobs}, presets as 'mixed' assigns them, CPU costs "
        "(one idle core per job)\n"
    )
    print(
        "| azimuth steps | points/scan | CPU s per pair (5 scans + voxels + stereo + BEV) | hours | GB |"
    )
    print("|---|---|---|---|---|")
    for steps in a.azimuth_steps:
        seq_cpu, seq_bytes, pts = [], [], []
        for p in presets:
            r = per_preset[p]
            c = r["steps"][steps]
            pair = every * c["scan"] + c["vox"] + r["other"]
            seq_cpu.append(r["world_cpu"] + pairs_per_seq * pair)
            seq_bytes.append(a.frames * c["b_scan"] + pairs_per_seq * (c["b_vox"] + r["b_other"]))
            pts.append(c["points"])
        hours = (
            max(seq_cpu) * rounds / 3600
            if a.jobs >= len(seqs)
            else sum(seq_cpu) / len(seqs) * rounds / 3600
        )
        pair_s = (sum(seq_cpu) - sum(per_preset[p]["world_cpu"] for p in presets)) / (
            len(seqs) * pairs_per_seq
        )
        print(
            f"| {steps} | {np.mean(pts):.0f} | {pair_s:.2f} | {hours:.2f} | {sum(seq_bytes) / 1e9:.1f} |"
        )


# -------------------------------------------------------------------------------------- stats
def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = img.copy()
    cv2.putText(out, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _preview(
    scan_bev,
    vox_bev: np.ndarray,
    truth: np.ndarray,
    left: np.ndarray | None,
    right: np.ndarray | None,
    title: str,
) -> np.ndarray:  # noqa: ANN001
    """One PNG: scan BEV (with the inpaint mask) | voxel GT BEV | world truth, and below the
    stereo pair at 15/32 resolution (left out for samples made with ``--no-stereo``). BEVs
    drawn 1.5x (nearest), forward to the right."""
    import cv2

    def big(rgb: np.ndarray) -> np.ndarray:
        return cv2.resize(rgb, None, fx=1.5, fy=1.5, interpolation=cv2.INTER_NEAREST)

    gap = np.full((384, 8, 3), 255, np.uint8)
    top = np.concatenate([
        _label(big(render_bev(scan_bev.classes, scan_bev.mask)), f"{title}: scan BEV"), gap,
        _label(big(render_bev(vox_bev)), "voxel ground truth (camera view)"), gap,
        _label(big(render_bev(truth)), "world truth"),
    ], axis=1)  # fmt: skip
    if left is None or right is None:
        return top
    half = [cv2.resize(im, (im.shape[1] * 15 // 32, im.shape[0] * 15 // 32), interpolation=cv2.INTER_AREA)
            for im in (left, right)]  # fmt: skip
    bottom = np.concatenate([_label(half[0], "image_2"), np.full((half[0].shape[0], 8, 3), 255, np.uint8),
                             _label(half[1], "image_3")], axis=1)  # fmt: skip
    w = max(top.shape[1], bottom.shape[1])

    def pad(im: np.ndarray) -> np.ndarray:
        return np.pad(im, ((0, 0), (0, w - im.shape[1]), (0, 0)), constant_values=255)

    return np.concatenate([pad(top), np.full((8, w, 3), 255, np.uint8), pad(bottom)], axis=0)


def _write_preview_png(path: Path, rgb: np.ndarray) -> None:
    """A 256-colour palette PNG (previews live in git: ~4x smaller than full RGB)."""
    import io

    from PIL import Image

    from perception.atomic import atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(rgb).quantize(256, method=Image.Quantize.MEDIANCUT).save(
        buf, format="PNG", optimize=True
    )
    atomic_write_bytes(path, buf.getvalue())


def _class_chart(counts: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.labels import TRAIN_NAMES, TRAIN_RGB

    ids = np.arange(1, 20)
    fig, ax = plt.subplots(figsize=(10, 4.2), dpi=110)
    width = 0.8 / len(counts)
    for n, c in enumerate(counts.values()):
        share = c[1:] / max(c[1:].sum(), 1)
        ax.bar(ids + (n - (len(counts) - 1) / 2) * width, np.where(share > 0, share, np.nan), width,
               color=TRAIN_RGB[1:] / 255.0, edgecolor="black", linewidth=0.5,
               hatch=["", "//", ".."][n % 3])  # fmt: skip
    ax.set_yscale("log")
    ax.set_xticks(ids, [TRAIN_NAMES[i] for i in ids], rotation=60, ha="right")
    ax.set_ylabel("share of labelled BEV cells")
    ax.set_title("Class distribution of the synthetic BEVs (bars in the class colours)")
    from matplotlib.patches import Patch

    handles = [Patch(facecolor="white", edgecolor="black", hatch=["", "//", ".."][n % 3], label=name)
               for n, name in enumerate(counts)]  # fmt: skip
    ax.legend(handles=handles, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_stats(a: argparse.Namespace) -> None:
    from perception.bev import scan_to_bev, voxels_to_bev
    from perception.io import Sequence
    from perception.labels import OBSTACLE_TRAIN, raw_to_train

    root = Path(a.data)
    img_dir = Path(a.img) if a.img else None
    if img_dir:
        img_dir.mkdir(parents=True, exist_ok=True)
    seq_dirs = sorted(p for p in (root / "sequences").iterdir() if (p / "synth.json").is_file())
    if not seq_dirs:
        raise SystemExit(f"{root}: no generated sequences (sequences/XX/synth.json)")
    rows: dict[str, list[dict]] = {}
    counts = {
        "voxel ground truth (camera view)": np.zeros(20, np.int64),
        "world truth (whole grid)": np.zeros(20, np.int64),
    }
    for sd in seq_dirs:
        cfg, manifest = read_manifest(sd)
        seq = Sequence(root, sd.name)
        calib, size = seq.calib, seq.image_size
        frames = [f for f in seq.voxel_frames if (sd / "bev_truth" / f"{f:06d}.npz").is_file()]
        resim = None
        if a.resimulate_azimuth:
            world, poses = sequence_world(cfg, int(sd.name))
            lcfg = dataclasses.replace(cfg.lidar, azimuth_steps=a.resimulate_azimuth)
            resim = (MeshScene(world.mesh, nthreads=1), poses, lcfg, ray_directions(lcfg))
        mid = frames[len(frames) // 2] if frames else None
        for f in frames:
            if resim:
                scene, poses, lcfg, dirs = resim
                s = simulate_scan(
                    scene, poses[f], lcfg, sequence_rng(cfg.seed, int(sd.name), 1, f), dirs
                )
                points, labels = s.points, s.labels
            else:
                points, labels = seq.scan(f), seq.labels(f)
            bev = scan_to_bev(points, raw_to_train(labels), calib, size)
            hull = bev.mask | bev.observed
            gt = voxels_to_bev(
                seq.voxel_labels(f), calib=calib, image_size=size, invalid=seq.voxel_invalid(f)
            )
            truth = np.load(sd / "bev_truth" / f"{f:06d}.npz")["classes"]
            obs = bev.classes[bev.observed]
            rows.setdefault(manifest["preset"], []).append({
                "unobserved": bev.mask.sum() / max(hull.sum(), 1),
                "hull": int(hull.sum()),
                "observed": int(bev.observed.sum()),
                "obst_obs": float(OBSTACLE_TRAIN[obs].mean()) if len(obs) else 0.0,
                "obst_gt": float(OBSTACLE_TRAIN[gt[gt > 0]].mean()) if (gt > 0).any() else 0.0,
                "gt_in_hull": float((gt[hull] > 0).mean()) if hull.any() else 0.0,
            })  # fmt: skip
            counts["voxel ground truth (camera view)"] += np.bincount(gt.ravel(), minlength=20)
            counts["world truth (whole grid)"] += np.bincount(truth.ravel(), minlength=20)
            if img_dir and f == mid and not a.resimulate_azimuth:
                stereo = (sd / "image_2" / f"{f:06d}.png").is_file()
                panel = _preview(bev, gt, truth, seq.image(f, 2) if stereo else None,
                                 seq.image(f, 3) if stereo else None,
                                 f"seq {sd.name} ({manifest['preset']}) frame {f}")  # fmt: skip
                _write_preview_png(img_dir / f"synth_seq{sd.name}.png", panel)
    print(
        f"\n### Single-scan BEV statistics ({root}, {'re-simulated at ' + str(a.resimulate_azimuth) + ' az' if a.resimulate_azimuth else 'scans as written'})\n"
    )
    print(
        "| preset | frames | unobserved share of hull, mean (std) [min, max] | hull cells | observed cells | obstacle share of observed | obstacle share of GT | GT cells in hull |"
    )
    print("|---|---|---|---|---|---|---|---|")
    everything = [r for rs in rows.values() for r in rs]
    for name, rs in [*sorted(rows.items()), ("all", everything)]:
        u = np.array([r["unobserved"] for r in rs])

        def m(key: str, rs: list[dict] = rs) -> float:
            return float(np.mean([r[key] for r in rs]))

        print(f"| {name} | {len(rs)} | {u.mean():.1%} ({u.std():.1%}) [{u.min():.1%}, {u.max():.1%}] | "
              f"{m('hull'):.0f} | {m('observed'):.0f} | {m('obst_obs'):.0%} | {m('obst_gt'):.0%} | {m('gt_in_hull'):.0%} |")  # fmt: skip
    from perception.labels import TRAIN_NAMES

    for name, c in counts.items():
        share = c[1:] / max(c[1:].sum(), 1)
        top = np.argsort(-share)[:10]
        print(
            f"\n{name} class shares: "
            + ", ".join(f"{TRAIN_NAMES[i + 1]} {share[i]:.1%}" for i in top)
        )
    if img_dir and not a.resimulate_azimuth:
        _class_chart(counts, img_dir / "synth_class_distribution.png")
        print(f"\nwrote {img_dir}/synth_seqXX.png and synth_class_distribution.png")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("costs", help="per-frame costs and the data set estimate")
    c.add_argument(
        "--presets",
        nargs="+",
        default=list(PRESET_NAMES),
        choices=PRESET_NAMES,
        help="world presets to measure",
    )
    c.add_argument(
        "--azimuth-steps",
        type=int,
        nargs="+",
        default=[1024, 2048],
        help="lidar azimuth steps to compare",
    )
    c.add_argument("--repeat", type=int, default=3, help="runs per timing (median)")
    c.add_argument(
        "--frames",
        type=int,
        default=SynthConfig().frames_per_sequence,
        help="frames per sequence (estimate, world size)",
    )
    c.add_argument(
        "--sequences", type=int, default=11, help="number of sequences (00..) for the estimate"
    )
    c.add_argument("--jobs", type=int, default=2, help="parallel processes for the estimate")
    c.add_argument("--seed", type=int, default=0, help="world seed")
    s = sub.add_parser("stats", help="occlusion statistics, previews and class chart of a sample")
    s.add_argument("--data", required=True, help="root of a generated sample (imagine synth --out)")
    s.add_argument(
        "--img", default="", help="folder for synth_seqXX.png and the class chart (none: no images)"
    )
    s.add_argument(
        "--resimulate-azimuth",
        type=int,
        default=0,
        help="re-cast the voxel frames' scans at this many azimuth steps",
    )
    a = ap.parse_args()
    (run_costs if a.cmd == "costs" else run_stats)(a)


if __name__ == "__main__":
    main()
