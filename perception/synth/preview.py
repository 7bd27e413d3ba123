"""Top-down colour pictures of a whole world (truth classes), for judging it by eye.

``python -m perception.synth.preview --out out --size 500 --seed 0`` writes
``out/world_<preset>.png`` for every preset, with a drive drawn in white.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from perception.render import render_bev, write_png
from perception.synth.world import PRESETS, World

__all__ = ["world_image", "main"]


def world_image(world: World, scale: float = 0.25, poses: np.ndarray | None = None) -> np.ndarray:
    """RGB (H, W, 3) of the world's truth raster, downscaled by ``scale``; the raised level is
    drawn slightly darker off-road so curbs show; ``poses`` (N, 4, 4) are drawn as a line."""
    rgb = render_bev(world.truth)
    n = world.frame.n
    size = (int(n * scale), int(n * scale))
    img = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    if poses is not None and len(poses):
        uv = world.frame.to_px(poses[:, :2, 3]) * scale
        pts = np.round(uv * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, (255, 255, 255), 1, cv2.LINE_AA, shift=4)
        p0 = tuple(int(v) for v in np.round(uv[0]))
        cv2.circle(img, p0, 4, (0, 0, 0), -1)
    return img


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out", help="folder for world_<preset>.png (default out)")
    ap.add_argument("--size", type=float, default=500.0, help="world side, metres")
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument("--scale", type=float, default=0.25, help="image pixels per 0.1 m raster pixel")
    ap.add_argument("--presets", nargs="*", default=sorted(PRESETS), help="presets to draw")
    args = ap.parse_args(argv)
    for name in args.presets:
        t = time.perf_counter()
        w = World.generate(name, args.seed, args.size)
        dt = time.perf_counter() - t
        poses = w.drive(1500, args.seed)
        path = Path(args.out) / f"world_{name}.png"
        write_png(path, world_image(w, args.scale, poses))
        print(f"{name}: {dt:.1f} s, {w.stats['n_triangles']} triangles -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
