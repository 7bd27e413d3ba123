"""How real does the synthetic world look? Single-scan BEV statistics of world presets beside
the same statistics of real SemanticKITTI maps.

Real side: the method's three published sequence-10 maps (github.com/yh675/PlanningByImagining,
``input/``, ``output/``; read as in ``bench/real_maps.py``), validation only, never trained on.
Synthetic side: for each preset and seed, a world is generated and driven; every ``--every``-th
frame one HDL-64E scan is cast and turned into the camera-view BEV (``scan_to_bev``), and the
world truth (``World.truth_bev``) is the ground truth. The scan is drawn the way the real maps
were: each point a 0.29 m square (``--point-footprint``, ``BevConfig.point_footprint_m``), read
at 0.2 m by nearest neighbour. The real maps' isolated returns are 4 x 4-pixel squares at
0.073 m per pixel; drawn one cell per point, the synthetic rings come out 1.3-1.8x sparser
beyond 10 m than the real ones only because of the drawing (``--point-footprint 0``, the
service's cell rule, the bench's rule before session 11). Both are cropped to the real maps'
extent (x in [0, 51.2) m, y in [-21.2, 21.2] m, 0.2 m cells) and scored by the same function
(``frame_stats``):

- unobserved share of the hull (hull = observed cells + inpainting mask),
- obstacle share of the ground truth inside the hull, and inside the mask only,
- observed share of the hull at 20-30 m and 30-41 m from the sensor,
- road width: twice the median distance to the road edge along the skeleton of the truth's
  road cells (class road only) within 30 m,
- class shares of the ground truth inside the hull,
- class shares of the observed cells (what the scan shows the network: the real scans observe
  terrain on 23 % of their cells, world v3.4's scans on 6 %),
- the hull's and the observed cells' share of the whole crop: how wide the scan's view is, and
  how many cells it hits at all.

The real ground truth covers only what the sequence's scans ever saw, so its shares are taken
inside the hull, where both kinds of truth are complete enough to compare.

    .venv/bin/python bench/realism.py --maps MAPS --presets rural village town mixed --seeds 0 1
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.labels import OBSTACLE_TRAIN, TRAIN_NAMES  # noqa: E402

RES = 0.2
REAL_FOOTPRINT_M = 0.29  # the real maps draw a point as 4 px at 51.2 / 700 m per px
ROWS, COLS = 212, 256  # the real maps' extent on 0.2 m cells
ROAD = TRAIN_NAMES.index("road")


@dataclass(frozen=True)
class FrameStats:
    """Statistics of one BEV (shares in [0, 1], width in metres; NaN where undefined)."""

    unobserved: float
    obstacle_gt: float
    obstacle_mask: float
    observed_20_30: float
    observed_30_41: float
    road_width_m: float
    classes: np.ndarray  # (20,) share of each train id among the truth's labelled hull cells
    observed_classes: np.ndarray | None = None  # (20,) share of each train id among observed cells
    hull_crop: float = float("nan")  # hull cells / all cells of the crop
    observed_crop: float = float("nan")  # observed cells / all cells of the crop


def _band(hull: np.ndarray, observed: np.ndarray, dist: np.ndarray, lo: float, hi: float) -> float:
    sel = hull & (dist >= lo) & (dist < hi)
    return float(observed[sel].mean()) if sel.any() else float("nan")


def road_width(gt: np.ndarray, dist: np.ndarray, max_range_m: float = 30.0) -> float:
    """Twice the median distance to the road edge (metres) along the skeleton of the road
    cells of ``gt`` (rows, cols) within ``max_range_m`` of the sensor."""
    from skimage.morphology import skeletonize

    road = (gt == ROAD).astype(np.uint8)
    road = cv2.morphologyEx(road, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if road.sum() < 50:
        return float("nan")
    # Cells outside the map are not road edges: pad with road so the border does not count.
    edt = cv2.distanceTransform(cv2.copyMakeBorder(road, 1, 1, 1, 1, cv2.BORDER_REPLICATE),
                                cv2.DIST_L2, 5)[1:-1, 1:-1]  # fmt: skip
    skel = skeletonize(road.astype(bool)) & (dist < max_range_m)
    if skel.sum() < 5:
        return float("nan")
    # A cell centre at edt d lies d cells from the nearest non-road cell centre: the road
    # spans 2d - 1 cells there.
    return float(np.median(2.0 * edt[skel] - 1.0) * RES)


def frame_stats(observed: np.ndarray, mask: np.ndarray, gt: np.ndarray,
                sensor_row: float, scan: np.ndarray | None = None) -> FrameStats:  # fmt: skip
    """Statistics of one BEV: ``observed`` and ``mask`` (rows, cols) bool, ``gt`` (rows, cols)
    uint8 train ids (0 = no truth), ``scan`` (rows, cols) the scan's own train ids (None: no
    observed class shares); the sensor sits at (``sensor_row``, -0.5) in cells."""
    rows, cols = observed.shape
    r = (np.arange(rows)[:, None] - sensor_row) * RES
    c = (np.arange(cols)[None, :] + 0.5) * RES
    dist = np.hypot(r, c)
    hull = observed | mask
    labelled = hull & (gt > 0)
    in_mask = mask & (gt > 0)
    obst = OBSTACLE_TRAIN[gt]
    hist = np.bincount(gt[labelled], minlength=20)[:20].astype(np.float64)
    seen = None
    if scan is not None:
        seen = np.bincount(scan[observed & (scan > 0)], minlength=20)[:20].astype(np.float64)
        seen /= max(seen.sum(), 1.0)
    return FrameStats(
        unobserved=float(mask.sum() / max(hull.sum(), 1)),
        obstacle_gt=float(obst[labelled].mean()) if labelled.any() else float("nan"),
        obstacle_mask=float(obst[in_mask].mean()) if in_mask.any() else float("nan"),
        observed_20_30=_band(hull, observed, dist, 20.0, 30.0),
        observed_30_41=_band(hull, observed, dist, 30.0, 41.0),
        road_width_m=road_width(gt, dist),
        classes=hist / max(hist.sum(), 1.0),
        observed_classes=seen,
        hull_crop=float(hull.mean()),
        observed_crop=float(observed.mean()),
    )


def real_stats(maps: Path) -> list[FrameStats]:
    from bench.real_maps import FRAMES, load_scene

    out = []
    for f in FRAMES:
        s = load_scene(maps, f)
        obs = s["input"] > 0
        rows = obs.shape[0]
        out.append(frame_stats(obs, s["mask"] & ~obs, s["gt"], (rows - 1) / 2, s["input"]))
    return out


def synthetic_stats(preset: str, seed: int, frames: int, every: int,
                    overrides: dict[str, object] | None = None,
                    porous_m: float = 0.0, footprint_m: float = 0.0) -> list[FrameStats]:  # fmt: skip
    from bench._synth_scans import camera_scans
    from perception.bev import BevConfig
    from perception.grid import DEFAULT_GRID
    from perception.synth.lidar import LidarConfig
    from perception.synth.world import PRESETS, World, with_overrides

    world = World.generate(with_overrides(PRESETS[preset], **(overrides or {})), seed)
    poses = world.drive(frames, seed)
    g = DEFAULT_GRID
    r0 = (g.rows - ROWS) // 2
    crop = slice(r0, r0 + ROWS)
    out = []
    lidar = LidarConfig(porous_vegetation_m=porous_m)
    frames_at = range(every // 2, frames, every)
    drawn = BevConfig(point_footprint_m=footprint_m)
    for _, bev, gt in camera_scans(world, poses, frames_at, seed, lidar, drawn):
        out.append(frame_stats(bev.observed[crop], bev.mask[crop], gt[crop],
                               g.rows / 2 - 0.5 - r0, bev.classes[crop]))  # fmt: skip
    return out


def _mean(xs: list[float]) -> float:
    a = np.asarray(xs, np.float64)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


def summary_row(name: str, stats: list[FrameStats], per_frame: bool = False) -> str:
    def pct(key: str, sep: str = " / ") -> str:
        vals = [getattr(s, key) for s in stats]
        if per_frame:
            return sep.join(f"{100 * v:.0f}" for v in vals)
        return f"{100 * _mean(vals):.1f}"

    def pair(a: str, b: str) -> str:
        # Per frame, a pair column lists each measure's frames: "41, 16, 14 / 19, 13, 8".
        return f"{pct(a, ', ')} / {pct(b, ', ')}"

    widths = [s.road_width_m for s in stats]
    w = (" / ".join(f"{v:.1f}" for v in widths) if per_frame else f"{_mean(widths):.1f}")
    cls = np.nanmean(np.stack([s.classes for s in stats]), axis=0)
    top = np.argsort(-cls)[:4]
    mix = ", ".join(f"{TRAIN_NAMES[i]} {100 * cls[i]:.0f}" for i in top if cls[i] > 0)
    seen = [s.observed_classes for s in stats if s.observed_classes is not None]
    shown = ""
    if seen:
        obs = np.mean(np.stack(seen), axis=0)
        shown = ", ".join(f"{TRAIN_NAMES[i]} {100 * obs[i]:.0f}" for i in np.argsort(-obs)[:4]
                          if obs[i] > 0)  # fmt: skip
    return (f"| {name} | {len(stats)} | {pct('unobserved')} | {pct('obstacle_gt')} | "
            f"{pct('obstacle_mask')} | {pair('observed_20_30', 'observed_30_41')} | "
            f"{w} | {mix} | {shown} | {pair('hull_crop', 'observed_crop')} |")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", type=Path, help="folder with input/ and output/ of the real maps")
    ap.add_argument("--presets", nargs="+", default=["rural", "village", "town"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--frames", type=int, default=600, help="drive length, 10 Hz frames")
    ap.add_argument("--every", type=int, default=40, help="a scan every N frames")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="WorldConfig overrides applied to every preset (ranges: a,b)")  # fmt: skip
    ap.add_argument("--porous", type=float, default=None, metavar="M",
                    help="lidar: mean depth of returns inside foliage (LidarConfig."
                    "porous_vegetation_m; default: what imagine synth uses for the preset, "
                    "1.0 for the world-v3 presets, 0 for the v2 ones)")  # fmt: skip
    ap.add_argument("--point-footprint", type=float, default=REAL_FOOTPRINT_M, metavar="M",
                    help="draw each synthetic scan point as a square of this side "
                    f"(default {REAL_FOOTPRINT_M}: as the real maps; 0: the service's cell rule)")  # fmt: skip
    args = ap.parse_args()
    from bench.world_headroom import parse_overrides
    from perception.synth.cli import default_porous_foliage

    overrides = parse_overrides(args.set)
    print("| source | frames | unobserved % of hull | obstacle % of truth in hull | "
          "obstacle % of truth in mask | observed % of hull 20-30 / 30-41 m | road width m | "
          "truth classes in hull % | observed classes % | hull / observed % of the crop |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---|---:|---|---|---|")
    if args.maps:
        print(summary_row("real (frames 45 / 150 / 285)", real_stats(args.maps), per_frame=True))
    mixed: list[FrameStats] = []
    for name in args.presets:
        if name == "mixed":
            continue
        t0 = time.perf_counter()
        stats = [s for seed in args.seeds
                 for s in synthetic_stats(name, seed, args.frames, args.every, overrides,
                                          default_porous_foliage(name) if args.porous is None
                                          else args.porous, args.point_footprint)]  # fmt: skip
        mixed += stats
        print(summary_row(f"{name} ({time.perf_counter() - t0:.0f} s)", stats), flush=True)
    if "mixed" in args.presets and mixed:
        print(summary_row("mixed (all of the above)", mixed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
