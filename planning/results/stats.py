"""Aggregates over scenes: paired means, bootstrap confidence intervals, cuts and targets.

Per scene and start mode, the path steps (moves) and replans of a column are averaged over the
trials that reached the goal on *every* column (paired: all columns are compared on the same
start/goal pairs; a scene with no such trial drops out of the step and replan aggregates). The
aggregate of a column is the mean over scenes of these per-scene means, so each scene weighs
the same. Success is pooled (reached / trials over all scenes); replans (no path found) are
pooled over the trials in which A* found no path.

95% confidence intervals: percentile bootstrap over scenes (``B`` resamples of the scenes with
replacement, ``numpy.random.default_rng(seed)``); derived numbers (relative cuts, the share of
the baseline-to-GT gap closed) are computed on every resample, so their intervals carry the
pairing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Targets",
    "combine_modes",
    "scene_means",
    "aggregate",
    "check_targets",
    "fmt_ci",
]

Records = Mapping[str, Mapping[str, Sequence]]  # column -> {"outcome", "moves", "replans"}


@dataclass(frozen=True)
class Targets:
    """Targets for the inpainted column against the baseline (None: not a target).

    The defaults are the voxel-truth protocol's (the method's); ``for_truth("world")`` gives
    the complete-world-truth protocol's. Success (goals reached) must be at least the
    baseline's minus ``success_slack`` overall and in every difficulty bucket.
    """

    steps_cut: float | None = None  # relative cut in path steps
    replans_cut: float | None = None  # relative cut in replans
    gap_closed: float | None = 0.75  # share of the baseline-to-GT gap in path steps
    success_slack: float = 0.005  # success >= baseline - this (0.5 points)
    beat: str | None = "nearest"  # gap closed ahead of this column, bootstrap CI above 0

    @classmethod
    def for_truth(cls, truth: str) -> Targets:
        if truth == "world":
            return cls(steps_cut=0.10, replans_cut=0.30, gap_closed=None, beat=None)
        return cls()


def combine_modes(per_mode: Sequence[Records]) -> dict[str, dict[str, list]]:
    """Concatenate the records of several start modes (same columns) into one."""
    cols = list(per_mode[0])
    return {
        c: {k: [v for rec in per_mode for v in rec[c][k]] for k in ("outcome", "moves", "replans")}
        for c in cols
    }


def scene_means(records: Records, columns: Sequence[str]) -> tuple[np.ndarray, np.ndarray, int]:
    """Paired means of one scene -> (steps (C,), replans (C,), paired trial count); NaN when no
    trial reached the goal on every column."""
    ok = np.logical_and.reduce(
        [np.asarray(records[c]["outcome"]) == "reached" for c in columns]
    )
    n = int(ok.sum())
    if n == 0:
        nan = np.full(len(columns), np.nan)
        return nan, nan.copy(), 0
    steps = np.array([np.asarray(records[c]["moves"], float)[ok].mean() for c in columns])
    replans = np.array([np.asarray(records[c]["replans"], float)[ok].mean() for c in columns])
    return steps, replans, n


def _ci(samples: np.ndarray, point: float) -> dict:
    """Point estimate and the 2.5 / 97.5 percentiles of its bootstrap samples (NaN-free)."""
    s = samples[np.isfinite(samples)]
    if not np.isfinite(point):
        return {"mean": None, "lo": None, "hi": None}
    if s.size == 0:
        return {"mean": float(point), "lo": None, "hi": None}
    lo, hi = np.percentile(s, [2.5, 97.5])
    return {"mean": float(point), "lo": float(lo), "hi": float(hi)}


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den != 0, num / np.where(den != 0, den, 1.0), np.nan)


def _gap(base: np.ndarray, x: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Share of the baseline-to-GT gap closed: (base - x) / (base - gt), NaN where base <= gt."""
    den = np.asarray(base - gt, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, (base - x) / np.where(den > 0, den, 1.0), np.nan)


def aggregate(
    scenes: Sequence[Records],
    columns: Sequence[str],
    baseline: str,
    gt: str,
    *,
    boot: int = 2000,
    seed: int = 0,
    ours: str | None = None,
) -> dict:
    """Aggregate of several scenes' records (one start mode, or modes combined).

    -> ``{"scenes", "paired_scenes", "paired_trials", "columns": {c: {"steps", "replans",
    "success", "replans_no_path"}}, "vs_baseline": {c: {"steps_cut", "replans_cut"}},
    "gap_closed": {c: ...}, "vs_ours": {c: {"gap_closed_diff", "success_diff"}}}``, every
    number a ``{"mean", "lo", "hi"}`` (None where undefined). ``vs_ours`` (when ``ours`` is
    given): ours minus each other column, paired on the same bootstrap resamples.
    """
    cols = list(columns)
    ib, ig = cols.index(baseline), cols.index(gt)
    means = [scene_means(r, cols) for r in scenes]
    steps = np.array([m[0] for m in means]).reshape(len(scenes), len(cols))
    replans = np.array([m[1] for m in means]).reshape(len(scenes), len(cols))
    paired = np.isfinite(steps[:, 0]) if len(scenes) else np.zeros(0, bool)
    steps, replans = steps[paired], replans[paired]
    # Pooled counts per scene: reached, trials, no-path trials and their replans.
    counts = np.zeros((len(scenes), len(cols), 4))
    for i, rec in enumerate(scenes):
        for j, c in enumerate(cols):
            outcome = np.asarray(rec[c]["outcome"])
            rp = np.asarray(rec[c]["replans"], float)
            counts[i, j] = [(outcome == "reached").sum(), outcome.size,
                            (outcome == "no_path").sum(), rp[outcome == "no_path"].sum()]
    rng = np.random.default_rng(seed)
    n = len(steps)
    idx = rng.integers(0, n, size=(boot, n)) if n else np.zeros((boot, 0), int)
    idx_all = rng.integers(0, len(scenes), size=(boot, len(scenes))) if len(scenes) else None

    def boot_mean(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if n == 0:
            return np.full(len(cols), np.nan), np.full((boot, len(cols)), np.nan)
        return x.mean(0), x[idx].mean(1)

    s_pt, s_bs = boot_mean(steps)
    r_pt, r_bs = boot_mean(replans)
    sums = counts.sum(0)
    bsums = counts[idx_all].sum(1) if idx_all is not None else np.zeros((boot, len(cols), 4))
    out: dict = {
        "scenes": len(scenes),
        "paired_scenes": int(n),
        "paired_trials": int(sum(m[2] for m in means)),
        "columns": {},
        "vs_baseline": {},
        "gap_closed": {},
        "vs_ours": {},
    }
    for j, c in enumerate(cols):
        out["columns"][c] = {
            "steps": _ci(s_bs[:, j], s_pt[j]),
            "replans": _ci(r_bs[:, j], r_pt[j]),
            "success": _ci(_ratio(bsums[:, j, 0], bsums[:, j, 1]),
                           float(_ratio(sums[j, 0], sums[j, 1]))),
            "replans_no_path": _ci(_ratio(bsums[:, j, 3], bsums[:, j, 2]),
                                   float(_ratio(sums[j, 3], sums[j, 2]))),
            "trials": int(sums[j, 1]),
            "no_path": int(sums[j, 2]),
        }
        if j in (ib,):
            continue
        out["vs_baseline"][c] = {
            "steps_cut": _ci(1 - _ratio(s_bs[:, j], s_bs[:, ib]),
                             float(1 - _ratio(s_pt[j], s_pt[ib]))),
            "replans_cut": _ci(1 - _ratio(r_bs[:, j], r_bs[:, ib]),
                               float(1 - _ratio(r_pt[j], r_pt[ib]))),
        }
        if j != ig:
            # Undefined where the baseline is no longer than the GT drive (no gap to close).
            out["gap_closed"][c] = _ci(
                _gap(s_bs[:, ib], s_bs[:, j], s_bs[:, ig]),
                float(_gap(s_pt[ib], s_pt[j], s_pt[ig])),
            )
    if ours is not None and ours in cols:
        jo = cols.index(ours)
        succ_bs = _ratio(bsums[:, :, 0], bsums[:, :, 1])
        succ_pt = _ratio(sums[:, 0], sums[:, 1])
        for j, c in enumerate(cols):
            if j == jo:
                continue
            d: dict = {"success_diff": _ci(succ_bs[:, jo] - succ_bs[:, j],
                                           float(succ_pt[jo] - succ_pt[j]))}
            if j not in (ib, ig):
                d["gap_closed_diff"] = _ci(
                    _gap(s_bs[:, ib], s_bs[:, jo], s_bs[:, ig])
                    - _gap(s_bs[:, ib], s_bs[:, j], s_bs[:, ig]),
                    float(_gap(s_pt[ib], s_pt[jo], s_pt[ig]) - _gap(s_pt[ib], s_pt[j], s_pt[ig])),
                )
            out["vs_ours"][c] = d
    return out


def check_targets(
    overall: Mapping[str, dict],
    buckets: Mapping[str, Mapping[str, dict]],
    ours: str,
    baseline: str,
    targets: Targets = Targets(),
) -> list[dict]:
    """Targets as rows ``{"target", "values": {mode: value}, "met": bool | None}``.

    ``overall``: mode -> ``aggregate``; ``buckets``: bucket -> mode -> ``aggregate``. A target
    is met when it holds in every mode (None when some value is undefined).
    """
    rows = []

    def row(label: str, get, ok) -> None:
        values = {m: get(a) for m, a in overall.items()}
        met = None if any(v is None for v in values.values()) else all(
            ok(v) for v in values.values()
        )
        rows.append({"target": label, "values": values, "met": met})

    if targets.steps_cut is not None:
        t_steps = targets.steps_cut
        row(f"path steps cut >= {t_steps:.0%}",
            lambda a: a["vs_baseline"][ours]["steps_cut"]["mean"], lambda v: v >= t_steps)
    if targets.replans_cut is not None:
        t_rep = targets.replans_cut
        row(f"replans cut >= {t_rep:.0%}",
            lambda a: a["vs_baseline"][ours]["replans_cut"]["mean"], lambda v: v >= t_rep)
    if targets.gap_closed is not None:
        t_gap = targets.gap_closed
        row(f"baseline-to-GT gap closed >= {t_gap:.0%}",
            lambda a: a["gap_closed"][ours]["mean"], lambda v: v >= t_gap)
    if targets.beat is not None:
        beat = targets.beat

        def lo_diff(a: dict) -> float | None:
            d = a.get("vs_ours", {}).get(beat, {}).get("gap_closed_diff")
            return None if d is None else d["lo"]

        row(f"gap closed ahead of {beat} (lower 95% bound of ours - {beat} > 0)", lo_diff,
            lambda v: v > 0)
    slack = targets.success_slack
    short: dict[str, list[str]] = {}
    undefined_s = False
    for m in overall:
        short[m] = []
        scopes = [("overall", overall[m])] + [(b, pm[m]) for b, pm in buckets.items()]
        for name, agg in scopes:
            o = agg["columns"][ours]["success"]["mean"]
            base = agg["columns"][baseline]["success"]["mean"]
            if o is None or base is None:
                undefined_s = True
            elif o < base - slack - 1e-12:
                short[m].append(f"{name} {100 * (o - base):+.1f} pt")
    rows.append({
        "target": f"success >= the baseline's - {100 * slack:.1f} points, overall and in every "
                  "difficulty bucket",
        "values": {m: ", ".join(w) or "met" for m, w in short.items()},
        "met": None if undefined_s and not any(short.values()) else not any(short.values()),
    })
    # Never worse than the baseline (steps and replans) in any difficulty bucket.
    worse: dict[str, list[str]] = {}
    undefined = False
    for m in overall:
        worse[m] = []
        for b, per_mode in buckets.items():
            cols = per_mode[m]["columns"]
            for k in ("steps", "replans"):
                o, base = cols[ours][k]["mean"], cols[baseline][k]["mean"]
                if o is None or base is None:
                    undefined = True
                elif o > base + 1e-9:
                    worse[m].append(f"{b} {k}")
    rows.append({
        "target": "never worse than the baseline in any difficulty bucket",
        "values": {m: ", ".join(w) or "never worse" for m, w in worse.items()},
        "met": None if undefined and not any(worse.values()) else not any(worse.values()),
    })
    return rows


def fmt_ci(ci: Mapping, digits: int = 1, pct: bool = False) -> str:
    """``mean [lo, hi]``; percentages when ``pct``; ``-`` when undefined."""
    if ci.get("mean") is None:
        return "-"
    k = 100.0 if pct else 1.0
    unit = "%" if pct else ""
    text = f"{k * ci['mean']:.{digits}f}{unit}"
    if ci.get("lo") is not None:
        text += f" [{k * ci['lo']:.{digits}f}, {k * ci['hi']:.{digits}f}]"
    return text
