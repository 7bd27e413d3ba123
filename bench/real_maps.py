"""The replanning study on real SemanticKITTI maps: the method's three published sequence-10
scenes (frames 45, 150, 285).

Source: the method's public demo repository (github.com/yh675/PlanningByImagining, MIT
licence; maps derived from SemanticKITTI, CC BY-NC-SA 3.0): ``input/0000NN_s10_input.png``
(the lidar BEV, white = to inpaint), ``output/0000NN_s10_output.png`` (the ground truth) and
``all_tests/0000NN_s10_test.png`` (the method's own GAN fill). They are validation data only:
never used to train or tune anything here, and not shipped (the licence of the underlying data
is non-commercial); pass the folder holding those three sub-folders.

The PNGs are 700 x 580 px with the sensor at the middle of the left edge; they are read as
spanning x in [0, 51.2) m (0.0731 m per pixel, as the SemanticKITTI volume) and resampled by
nearest neighbour to 0.2 m cells (256 x 212), the resolution the shipped network expects.
Columns: ``input`` (unknown = free, the baseline), ``ours`` (the shipped network, trust-aware:
only observed obstacles are walls, imagined cells cost ``planning.belief.DEFAULT_TRUST``),
``ours-walls`` (its argmax, imagined obstacles as walls, the method's rule), ``method-GAN``
(the published fill as walls), ``nearest`` (walls) and ``GT``. Trials: 50 per start mode and
scene on cells free in the ground truth and the input (goals inside a fill's walls are kept:
losing them is what this measures), seed 0.

    .venv/bin/python bench/real_maps.py --maps /path/to/PlanningByImagining
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from perception.inpainting.baselines import nearest_fill
from perception.inpainting.infer import DEFAULT_WEIGHTS, Inpainter
from perception.render import read_bev_png
from planning.belief import DEFAULT_TRUST, cell_sources, trust_costs
from planning.evaluate import run_study, summarize
from planning.grid import obstacle_grid
from planning.simulate import SimConfig
from planning.trials import StartMode, common_free, sample_trials, sensor_cell

FRAMES = ("000045", "000150", "000285")
METRES_PER_PX = 51.2 / 700


def _resample(a: np.ndarray) -> np.ndarray:
    h, w = a.shape
    size = (int(round(w * METRES_PER_PX / 0.2)), int(round(h * METRES_PER_PX / 0.2)))
    return cv2.resize(a.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)


def load_scene(root: Path, frame: str) -> dict[str, np.ndarray]:
    """-> {"input", "mask", "gt", "gan"} on 0.2 m cells (train ids; mask bool)."""
    inp, mask = read_bev_png(root / "input" / f"{frame}_s10_input.png")
    gt, _ = read_bev_png(root / "output" / f"{frame}_s10_output.png")
    gan, _ = read_bev_png(root / "all_tests" / f"{frame}_s10_test.png")
    # The GAN images are 4 px smaller (696 x 576): pad with unknown to the input's size.
    pad = np.zeros_like(inp)
    pad[: gan.shape[0], : gan.shape[1]] = gan
    return {"input": _resample(inp), "mask": _resample(mask).astype(bool), "gt": _resample(gt),
            "gan": _resample(pad)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", required=True, type=Path)
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    inp = Inpainter.load(args.weights, threads=2)
    cfg = SimConfig()
    print(f"weights {inp.version}, calibration {'on' if inp.calibration else 'off'}, trust "
          f"{DEFAULT_TRUST.kind.value}:{DEFAULT_TRUST.lam:g}, {args.trials} trials per start "
          "mode and scene")
    print("| scene | start | column | success | path steps (paired) | replans (paired) |")
    print("|---|---|---|---:|---:|---:|")
    for frame in FRAMES:
        s = load_scene(args.maps, frame)
        res = inp(s["input"], s["mask"])
        lethal, cost = trust_costs(cell_sources(s["input"], res.classes), res.obstacle_prob,
                                   DEFAULT_TRUST)
        beliefs = {
            "input": obstacle_grid(s["input"]),
            "ours": lethal,
            "ours-walls": obstacle_grid(res.classes),
            "method-GAN": obstacle_grid(s["gan"]),
            "nearest": obstacle_grid(nearest_fill(s["input"], s["mask"])),
            "GT": obstacle_grid(s["gt"]),
        }
        gt = beliefs["GT"]
        free = common_free([gt, beliefs["input"]])
        for mode in (StartMode.FIXED, StartMode.RANDOM):
            trials = sample_trials(free, args.trials, mode, args.seed,
                                   center=sensor_cell(free.shape), sigma=10.0)
            # A goal inside a fill's walls cannot be planned to on that map: it is lost there.
            results = {}
            for name, b in beliefs.items():
                ok = [t for t in trials.trials if not b[t.goal] and not b[t.start]]
                sub = type(trials)(trials.mode, trials.seed, trials.shape, tuple(ok),
                                   trials.center, trials.sigma)
                rs = run_study({name: b}, gt, sub, cfg, progress=False,
                               costs={"ours": cost} if name == "ours" else None)[name]
                lost = len(trials.trials) - len(ok)
                results[name] = (rs, lost, ok)
            reached_all = set.intersection(*[
                {t for t, r in zip(ok, rs, strict=True) if r.reached}
                for rs, _, ok in results.values()])
            for name, (rs, _lost, ok) in results.items():
                summ = summarize(rs)
                paired = [r for t, r in zip(ok, rs, strict=True) if t in reached_all]
                steps = np.mean([r.moves for r in paired]) if paired else float("nan")
                rep = np.mean([r.replans for r in paired]) if paired else float("nan")
                print(f"| {frame} | {mode.value} | {name} | {summ.reached}/{len(trials.trials)} "
                      f"| {steps:.1f} | {rep:.2f} |")


if __name__ == "__main__":
    main()
