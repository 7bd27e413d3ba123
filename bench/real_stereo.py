"""The camera path on a real KITTI stereo frame: what the segmenter sees, how well the stereo
map's obstacle / free cells agree with the lidar's, and whether goals on the road are planned.

Data (validation only, never trained on, not shipped): KITTI stereo 2015 training frame
000046_10 from the sample data of a public stereo repository (github.com/mli0603/
stereo-transformer, ``sample_data/KITTI_2015/training/{image_2,image_3,disp_occ_0}/``; KITTI is
CC BY-NC-SA 3.0). ``disp_occ_0`` is the benchmark's disparity ground truth, accumulated from
the Velodyne: it is the lidar truth here. Calibration: ``perception.io.nominal_kitti_calib`` (the KITTI colour pair, fx 721.5377,
cx 609.5593, cy 172.854, baseline 0.5327 m, the same in KITTI 2015, with the nominal velodyne
mount; the sample ships no calib file).

Measures:

* segmenter: share of each predicted class over the image, and of "road" in the patch of road
  straight in front of the car (rows 300-375, columns 450-800);
* obstacle / free agreement with the lidar geometry map (the ground model of
  ``perception.geometry`` on the lidar-disparity cloud) on the cells both observe, for the SGBM
  map with segmenter labels, with and without geometry deciding obstacles, with and without
  the stereo confidence mask (``perception.stereo.confidence``; the service's default);
* goals on the visible road 20-30 m ahead planned through ``planning.pipeline.plan`` with the
  shipped weights: the service's defaults (confidence on, geometry auto, the view mask), then
  geometry off, strict confidence, and the hull mask.

    .venv/bin/python bench/real_stereo.py --frame /path/to/KITTI_2015/training --name 000046_10
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

# bench/service.py would shadow the service package when this runs as a script.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.errors import InputError
from perception.geometry import OBSTACLE, STEREO_DEFAULT_GEOMETRY, UNKNOWN
from perception.grid import DEFAULT_GRID as G
from perception.inpainting.infer import Inpainter
from perception.io import nominal_kitti_calib
from perception.labels import OBSTACLE_TRAIN, TRAIN_NAMES
from perception.pipeline import (
    points_to_bev_map,
    points_to_bev_map_with_geometry,
    stereo_disparity,
    stereo_to_points,
)
from perception.segmentation.segmenter import Segmenter, default_segmenter
from perception.stereo.confidence import (
    DEFAULT_CONFIDENCE,
    STRICT_LABEL_PROB,
    confident_disparity,
    segment_with_probability,
)
from perception.stereo.sgbm import SgbmConfig
from planning.pipeline import Models, PlanQuery, StereoInput, Timer, plan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", required=True, type=Path, help="KITTI 2015 training folder")
    ap.add_argument("--name", default="000046_10")
    ap.add_argument("--seg-weights", type=Path, default=None,
                    help="segmenter to use (default weights/segmenter.pt)")
    args = ap.parse_args()
    left = cv2.imread(str(args.frame / "image_2" / f"{args.name}.png"))[:, :, ::-1].copy()
    right = cv2.imread(str(args.frame / "image_3" / f"{args.name}.png"))[:, :, ::-1].copy()
    gt = cv2.imread(str(args.frame / "disp_occ_0" / f"{args.name}.png"), cv2.IMREAD_UNCHANGED)
    gt_disp = np.where(gt > 0, gt.astype(np.float32) / 256.0, 0.0).astype(np.float32)
    calib = nominal_kitti_calib()  # KITTI 2015 uses the same colour pair
    h, w = left.shape[:2]
    seg = default_segmenter() if args.seg_weights is None else Segmenter.load(args.seg_weights)
    labels = seg(left)
    share = np.bincount(labels.ravel(), minlength=len(TRAIN_NAMES)) / labels.size
    top = np.argsort(share)[::-1][:6]
    road_patch = labels[300:375, 450:800]
    print(f"frame {args.name}, {w}x{h} px")
    print("| segmenter class | share of the image |")
    print("|---|---:|")
    for k in top:
        print(f"| {TRAIN_NAMES[k] if k else 'none'} | {100 * share[k]:.1f} % |")
    print(f"| road in the road patch ahead | {100 * np.mean(road_patch == 9):.1f} % "
          f"(car {100 * np.mean(road_patch == 1):.1f} %) |")

    # The lidar geometry map: the ground model on the lidar-disparity cloud (every pixel kept).
    every = np.ones((h, w), np.uint8)
    lidar_pts = stereo_to_points(left, right, calib, disparity=gt_disp, labels=every)
    truth = points_to_bev_map_with_geometry(lidar_pts, calib, (w, h), G).geometry.state
    print()
    print("| stereo map (SGBM + segmenter) | stereo confidence | cells both observe | stereo "
          "cells | obstacle / free agreement with the lidar geometry map |")
    print("|---|---|---:|---:|---:|")
    labels_p, prob = segment_with_probability(seg, left)
    strict = replace(DEFAULT_CONFIDENCE, min_label_prob=STRICT_LABEL_PROB)
    for conf in ("off", "on", f"on, label p >= {STRICT_LABEL_PROB}"):
        if conf == "off":
            sgbm = stereo_disparity(left, right, SgbmConfig())
        else:
            sgbm = confident_disparity(
                left, right, SgbmConfig(), calib.focal * calib.baseline,
                DEFAULT_CONFIDENCE if conf == "on" else strict, label_prob=prob).disparity
        pts = stereo_to_points(left, right, calib, disparity=sgbm, labels=labels)
        plain = points_to_bev_map(pts, calib, (w, h), G).classes
        geo = points_to_bev_map_with_geometry(pts, calib, (w, h), G,
                                              geometry=STEREO_DEFAULT_GEOMETRY)
        for name, classes in (("labels decide", plain),
                              ("geometry decides (auto)", geo.bev.classes)):
            both = (classes > 0) & (truth != UNKNOWN)
            agree = OBSTACLE_TRAIN[classes[both]] == (truth[both] == OBSTACLE)
            print(f"| {name} | {conf} | {int(both.sum())} | {int((classes > 0).sum())} | "
                  f"{100 * agree.mean():.1f} % |")
        print(f"label / geometry conflicts (confidence {conf}): {geo.conflicts}")

    inp = Inpainter.default(threads=2)
    print()
    print("| goal (x, y) m | confidence on, geometry auto | on, geometry off | strict, geometry auto |"
          " on, auto, hull mask |")
    print("|---|---|---|---|---|")
    for goal in ((20.0, 0.0), (25.0, 0.0), (30.0, 0.0), (25.0, -3.0)):
        row = []
        for conf, mode, mask in (("on", "auto", "view"), ("on", "off", "view"),
                                 ("strict", "auto", "view"), ("on", "auto", "hull")):
            models = Models(inpainter=inp, inpainter_error=None, segmenter=seg,
                            segmenter_error=None, stereo=SgbmConfig(), stereo_error=None,
                            geometry=mode, stereo_mask=mask,  # type: ignore[arg-type]
                            stereo_confidence=DEFAULT_CONFIDENCE if conf == "on" else strict)
            try:
                out = plan(StereoInput(left, right, None, calib), PlanQuery(goal=goal), models,
                           G, Timer())
                row.append(f"{out.status}, {out.length_m:.1f} m" if out.path else out.status)
            except InputError as exc:
                row.append(f"refused ({exc.field}): {exc.reason[:60]}")
        print(f"| {goal[0]:g}, {goal[1]:g} | " + " | ".join(row) + " |")

if __name__ == "__main__":
    main()
