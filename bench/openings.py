"""How many openings of the world truth each planner's walls close inside the inpaint mask.

Openings (``planning.openings``): free cells of the complete world truth that connect two free
regions across an obstacle line (driveways, gates, side streets). For every pair of a sequence
it compares the walls the planner sees under

* ``argmax``: the network's argmax map, imagined obstacles as walls (the method's rule);
* ``nearest``: the nearest-label fill as walls;
* ``trust``: the trust-aware belief (only observed obstacles are walls; the default);
* ``trust, lethal p >= P``: the same with calibrated imagined cells above P as walls;

and prints the share of openings (and of their cells) that are closed. Needs pairs with
``target_world`` and the inpainting weights (their calibration file is applied when present).

    .venv/bin/python bench/openings.py --data data/pairs2 --sequences 10
"""

from __future__ import annotations

import argparse

from tqdm import tqdm

from perception.inpainting.baselines import nearest_fill
from perception.inpainting.data import find_pairs, load_pair
from perception.inpainting.infer import DEFAULT_WEIGHTS, Inpainter
from planning.belief import TrustConfig, cell_sources, trust_costs
from planning.grid import obstacle_grid
from planning.openings import OpeningScore, find_openings, score_openings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--sequences", nargs="+", default=["10"])
    ap.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    ap.add_argument("--radius", type=float, default=10.0, help="closing radius, cells")
    ap.add_argument("--lethal-p", type=float, nargs="+", default=[0.9, 0.7, 0.5])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    args = ap.parse_args()
    files = find_pairs(args.data, [f"{int(s):02d}" for s in args.sequences])
    inp = Inpainter.load(args.weights, threads=args.threads)
    names = ("argmax", "nearest", "trust", *(f"trust, lethal p >= {p:g}" for p in args.lethal_p))
    totals = {n: [0, 0, 0, 0] for n in names}
    for f in tqdm(files, unit="pair", disable=not args.progress):
        classes, mask, world = load_pair(f, "world")
        labels, _ = find_openings(obstacle_grid(world), args.radius)
        res = inp(classes, mask)
        src = cell_sources(classes, res.classes)
        walls = {
            names[0]: obstacle_grid(res.classes),
            names[1]: obstacle_grid(nearest_fill(classes, mask)),
            names[2]: trust_costs(src, res.obstacle_prob, TrustConfig())[0],
        }
        for name, p in zip(names[3:], args.lethal_p, strict=True):
            walls[name] = trust_costs(src, res.obstacle_prob, TrustConfig(lethal_p=p))[0]
        region = mask & (classes == 0)
        for n, w in walls.items():
            s = score_openings(labels, w, region)
            t = totals[n]
            t[0] += s.openings
            t[1] += s.cells
            t[2] += s.closed
            t[3] += s.wall_cells
    print(f"{len(files)} pairs of sequence(s) {' '.join(args.sequences)}, closing radius "
          f"{args.radius:g} cells, weights version {inp.version}, calibration "
          f"{'on' if inp.calibration is not None else 'off'}")
    print("| planner walls | openings in the mask | closed | closed share | opening cells "
          "walled |")
    print("|---|---:|---:|---:|---:|")
    for n, (o, c, k, w) in totals.items():
        s = OpeningScore(o, c, k, w)
        print(f"| {n} | {o} | {k} | {100 * s.closed_share:.1f} % | {100 * s.cell_share:.1f} % |")


if __name__ == "__main__":
    main()
