"""Real-image sanity table of segmenters: on real KITTI frames, the share of each predicted
class, and how much of the road right in front of the car (bottom fifth of the image, middle
30 % of its width) is predicted as road.

Validation only (never trained on, not shipped). The frames used in docs/RESULTS.md: KITTI
object 000008 (``demo/data/kitti/000008.png``) and 000000 / 000007
(``tests/data/kitti/training/image_2/``) of github.com/open-mmlab/mmdetection3d (Apache-2.0
repository; KITTI is CC BY-NC-SA 3.0), and KITTI stereo 2015 000046_10 (``image_2``) from
github.com/mli0603/stereo-transformer's sample data.

    .venv/bin/python bench/real_segmenter.py --images A.png B.png --seg shipped=weights/segmenter.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from perception.labels import TRAIN_NAMES
from perception.segmentation.segmenter import Segmenter

SHOWN = ("road", "sidewalk", "car", "vegetation", "building", "terrain", "traffic-sign")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", nargs="+", type=Path, required=True)
    ap.add_argument("--seg", nargs="+", required=True, metavar="NAME=WEIGHTS")
    args = ap.parse_args()
    segs = {}
    for item in args.seg:
        name, _, path = item.partition("=")
        segs[name] = Segmenter.load(path)
    ids = [TRAIN_NAMES.index(n) for n in SHOWN]
    print("| image | segmenter | " + " | ".join(SHOWN) + " | none | road ahead is road |")
    print("|---|---|" + "---:|" * (len(SHOWN) + 2))
    totals: dict[str, list[float]] = {n: [] for n in segs}
    for img_path in args.images:
        rgb = cv2.imread(str(img_path))[:, :, ::-1].copy()
        h, w = rgb.shape[:2]
        for name, seg in segs.items():
            lab = seg(rgb)
            share = np.bincount(lab.ravel(), minlength=len(TRAIN_NAMES)) / lab.size
            patch = lab[int(0.8 * h):, int(0.35 * w):int(0.65 * w)]
            road = float(np.mean(patch == TRAIN_NAMES.index("road")))
            totals[name].append(road)
            cells = " | ".join(f"{100 * share[k]:.1f}" for k in ids)
            print(f"| {img_path.name} | {name} | {cells} | {100 * share[0]:.1f} | "
                  f"{100 * road:.1f} |")
    for name, roads in totals.items():
        print(f"mean 'road ahead is road', {name}: {100 * np.mean(roads):.1f} %")


if __name__ == "__main__":
    main()
