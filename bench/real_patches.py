"""Inpainting on real scans, scored where the truth is certain: observed patches hidden and
filled again.

Real maps: the method's three published SemanticKITTI sequence-10 scan BEVs
(github.com/yh675/PlanningByImagining ``input/``, read as in ``bench/real_maps.py``), validation
only, never trained on. For each map and pass, ``--patches`` non-overlapping square patches of
``--patch-m`` metres, each holding at least ``--min-observed`` observed cells, are hidden (their
observed cells become unknown and join the inpainting mask); every method fills the enlarged
mask, and is scored on the hidden observed cells only, against the scan's own labels:

- class accuracy: the filled class equals the scan's class,
- obstacle accuracy: the filled class and the scan's class agree on obstacle / free.

Methods: ``nearest`` (nearest observed label, ``perception.inpainting.baselines``) and each
``--weights`` file (the network, argmax classes). Passes are seeded, so every method sees the
same patches. ``--per-class`` adds, for the commonest true classes of the hidden cells, each
method's recall and its commonest wrong class, and the share of the hidden cells each method
gives each class (where a method trades one class for another).

    .venv/bin/python bench/real_patches.py --maps MAPS --weights weights/inpaint.pt NEW.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.labels import OBSTACLE_TRAIN  # noqa: E402


def hide_patches(classes: np.ndarray, rng: np.random.Generator, n: int, size: int,
                 min_observed: int, tries: int = 500) -> np.ndarray:  # fmt: skip
    """(H, W) bool: up to ``n`` non-overlapping ``size`` x ``size`` cell squares of the
    observed cells of ``classes`` (train ids, 0 unknown), each holding >= ``min_observed``
    observed cells; only their observed cells are set."""
    h, w = classes.shape
    obs = classes > 0
    taken = np.zeros((h, w), bool)
    hidden = np.zeros((h, w), bool)
    placed = 0
    for _ in range(tries):
        if placed >= n:
            break
        r, c = int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1))
        win = (slice(r, r + size), slice(c, c + size))
        if taken[win].any() or obs[win].sum() < min_observed:
            continue
        taken[win] = True
        hidden[win] = obs[win]
        placed += 1
    return hidden


def score(pred: np.ndarray, truth: np.ndarray, cells: np.ndarray) -> tuple[int, int, int]:
    """(cells, class hits, obstacle/free hits) of ``pred`` against ``truth`` on ``cells``."""
    p, t = pred[cells], truth[cells]
    return int(cells.sum()), int((p == t).sum()), int((OBSTACLE_TRAIN[p] == OBSTACLE_TRAIN[t]).sum())


def per_class_table(conf: dict[str, np.ndarray], top: int = 8) -> list[str]:
    """Markdown lines: recall per true class (rows: the ``top`` commonest true classes of the
    hidden cells) for each method of ``conf`` (name -> (20, 20) counts, true x predicted),
    with its commonest wrong class, then the predicted share of each class."""
    from perception.labels import TRAIN_NAMES

    names = list(conf)
    truth = next(iter(conf.values())).sum(1)
    rows = [c for c in np.argsort(-truth, kind="stable")[:top] if truth[c] > 0]
    out = ["| true class | cells | " + " | ".join(f"{n}: recall %, commonest wrong" for n in names) + " |",
           "|---|---:|" + "---|" * len(names)]  # fmt: skip
    for c in rows:
        cells = []
        for n in names:
            wrong = conf[n][c].copy()
            wrong[c] = 0
            j = int(np.argmax(wrong))
            miss = f"{TRAIN_NAMES[j]} {100 * wrong[j] / truth[c]:.0f}" if wrong[j] else "-"
            cells.append(f"{100 * conf[n][c, c] / truth[c]:.1f}, {miss}")
        out.append(f"| {TRAIN_NAMES[c]} | {int(truth[c])} | " + " | ".join(cells) + " |")
    out += ["", "| class | truth % | " + " | ".join(f"{n} %" for n in names) + " |",
            "|---|---:|" + "---:|" * len(names)]  # fmt: skip
    for c in rows:
        shares = [100 * conf[n][:, c].sum() / max(conf[n].sum(), 1) for n in names]
        out.append(f"| {TRAIN_NAMES[c]} | {100 * truth[c] / max(truth.sum(), 1):.1f} | "
                   + " | ".join(f"{x:.1f}" for x in shares) + " |")  # fmt: skip
    return out


def main() -> int:
    from bench.real_maps import FRAMES, load_scene
    from perception.inpainting.baselines import nearest_fill
    from perception.inpainting.infer import Inpainter

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", required=True, type=Path)
    ap.add_argument("--weights", nargs="+", default=["weights/inpaint.pt"])
    ap.add_argument("--passes", type=int, default=10, help="seeded passes per map")
    ap.add_argument("--patches", type=int, default=3, help="patches hidden per pass")
    ap.add_argument("--patch-m", type=float, default=8.0, help="patch side, metres")
    ap.add_argument("--min-observed", type=int, default=60, help="observed cells per patch")
    ap.add_argument("--per-class", action="store_true", help="also recall per true class")
    args = ap.parse_args()
    size = int(round(args.patch_m / 0.2))
    nets = {Path(w).stem if len(args.weights) > 1 else "network": Inpainter.load(w, threads=2)
            for w in args.weights}  # fmt: skip
    totals: dict[str, dict[str, np.ndarray]] = {}
    conf: dict[str, np.ndarray] = {}
    for frame in FRAMES:
        s = load_scene(args.maps, frame)
        inp, mask = s["input"], s["mask"] & (s["input"] == 0)
        for k in range(args.passes):
            rng = np.random.default_rng([k, int(frame)])
            hidden = hide_patches(inp, rng, args.patches, size, args.min_observed)
            if not hidden.any():
                continue
            holed = np.where(hidden, 0, inp).astype(np.uint8)
            m = mask | hidden
            fills = {"nearest": nearest_fill(holed, m)}
            for name, net in nets.items():
                fills[name] = net(holed, m).classes
            for name, pred in fills.items():
                t = totals.setdefault(name, {}).setdefault(frame, np.zeros(3, np.int64))
                t += score(pred, inp, hidden)
                np.add.at(conf.setdefault(name, np.zeros((20, 20), np.int64)),
                          (inp[hidden], pred[hidden]), 1)  # fmt: skip
    print(f"{args.passes} passes x {args.patches} patches of {args.patch_m:g} m per map")
    print("| method | " + " | ".join(f"{f} class / obstacle %" for f in FRAMES)
          + " | all: class % | all: obstacle % | hidden cells |")  # fmt: skip
    print("|---|" + "---|" * (len(FRAMES) + 3))
    for name, per in totals.items():
        cells = []
        for f in FRAMES:
            n, c, o = per.get(f, np.zeros(3))
            cells.append(f"{100 * c / max(n, 1):.1f} / {100 * o / max(n, 1):.1f}")
        n, c, o = sum(per.values())
        print(f"| {name} | " + " | ".join(cells)
              + f" | {100 * c / max(n, 1):.1f} | {100 * o / max(n, 1):.1f} | {n} |")  # fmt: skip
    if args.per_class and conf:
        print()
        print("\n".join(per_class_table(conf)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
