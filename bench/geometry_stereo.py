"""Does geometry help the stereo BEV? Obstacle accuracy on a map's own cells vs the voxel truth.

    .venv/bin/python bench/geometry_stereo.py --data data/synth2 --sequence 10 \\
        [--frames 12] [--segmenter]

For evenly spaced stereo frames of one synthetic sequence, the stereo map (SGBM disparity and
the true pixel labels; with ``--segmenter`` also the shipped segmenter's labels) is built by
``perception.pipeline.points_to_bev_map`` without geometry and with the two geometry presets,
and scored as ``imagine eval-stereo`` scores "obstacle acc. own vs voxel": the share of the
map's observed cells whose obstacle / free side matches ``voxels_to_bev`` (camera view,
invalid voxels dropped) where the truth is known. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.bev import voxels_to_bev  # noqa: E402
from perception.geometry import STEREO_GEOMETRY, GeometryConfig  # noqa: E402
from perception.inpainting.metrics import confusion, obstacle_scores  # noqa: E402
from perception.io import Sequence as KittiSequence  # noqa: E402
from perception.io import read_image, read_voxel_bits  # noqa: E402
from perception.labels import NUM_TRAIN  # noqa: E402
from perception.pipeline import (  # noqa: E402
    points_to_bev_map,
    points_to_bev_map_with_geometry,
    stereo_disparity,
    stereo_to_points,
)
from perception.segmentation.evaluate import read_semantic  # noqa: E402
from perception.stereo.evaluate import stereo_frames  # noqa: E402

SETTINGS: dict[str, GeometryConfig | None] = {
    "classes only (default)": None,
    "geometry, `GeometryConfig()` (no cleaning)": GeometryConfig(),
    "geometry, `STEREO_GEOMETRY` (cleaned, 2 points per obstacle)": STEREO_GEOMETRY,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sequence", default="10")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--segmenter", action="store_true", help="also the shipped segmenter")
    args = ap.parse_args()

    frames = stereo_frames(args.data, [args.sequence], args.frames)
    seq = KittiSequence(args.data, args.sequence)
    calib = seq.calib
    segmenter = None
    if args.segmenter:
        from perception.segmentation.segmenter import default_segmenter

        segmenter = default_segmenter()
    sources = ["true pixel labels"] + (["segmenter"] if segmenter is not None else [])
    conf = {(s, k): np.zeros((NUM_TRAIN, NUM_TRAIN), np.int64) for s in sources for k in SETTINGS}
    cells = {key: 0 for key in conf}
    secs = {key: 0.0 for key in conf}
    flips = {key: [0, 0] for key in conf}
    for fr in frames:
        left, right = read_image(fr.file("image_2")), read_image(fr.file("image_3"))
        h, w = left.shape[:2]
        inv = seq.voxel_path(fr.frame, "invalid")
        truth = voxels_to_bev(seq.voxel_labels(fr.frame), calib=calib, image_size=(w, h),
                              invalid=read_voxel_bits(inv) if inv.is_file() else None)
        disp = stereo_disparity(left, right)
        labels = {"true pixel labels": read_semantic(fr.file("semantic_2"))}
        if segmenter is not None:
            labels["segmenter"] = np.asarray(segmenter(left), np.uint8)
        for src, lab in labels.items():
            pts = stereo_to_points(left, right, calib, disparity=disp, labels=lab)
            for name, geo in SETTINGS.items():
                t0 = time.perf_counter()
                if geo is None:
                    classes = points_to_bev_map(pts, calib, (w, h)).classes
                else:
                    out = points_to_bev_map_with_geometry(pts, calib, (w, h), geometry=geo)
                    classes = out.bev.classes
                    c = out.geometry.conflicts
                    flips[src, name][0] += c.obstacle_to_free
                    flips[src, name][1] += c.free_to_obstacle
                secs[src, name] += time.perf_counter() - t0
                conf[src, name] += confusion(classes, truth, classes > 0)
                cells[src, name] += int((classes > 0).sum())

    n = len(frames)
    print(f"{n} frames of sequence {args.sequence} ({args.data}), SGBM disparity\n")
    print("| labels | map | cells / frame | obstacle acc. own vs voxel | "
          "conflicts / frame (obst->free, free->obst) | BEV ms / frame |")
    print("|---|---|---:|---:|---|---:|")
    for (src, name), c in conf.items():
        f = flips[src, name]
        flip = "" if SETTINGS[name] is None else f"{f[0] / n:.0f}, {f[1] / n:.0f}"
        print(f"| {src} | {name} | {cells[src, name] / n:.0f} | "
              f"{100 * obstacle_scores(c)['accuracy']:.1f} % | {flip} | "
              f"{1e3 * secs[src, name] / n:.0f} |")


if __name__ == "__main__":
    main()
