"""Calibrated obstacle probabilities: Platt scaling or isotonic regression of the network's
obstacle probability.

The network's obstacle probability ``p`` (the summed softmax of the obstacle classes, after
fusion) is over- or under-confident in ways that depend on the data it was trained on. A
two-parameter logistic map fitted on validation pairs,

    p_cal = sigmoid(a * logit(p) + b),

is monotone (it never reorders cells, so the argmax map is unchanged), keeps 0 and 1 fixed, and
is what temperature scaling becomes for a binary event (``a = 1 / T``) plus a bias; isotonic
regression (``fit_isotonic``, the default of ``imagine calibrate``) fits any monotone shape.
``imagine calibrate`` stores it beside the weights, in ``WEIGHTS.calibration.json`` (``sidecar``),
with the weights' version, so the 15 MB weights file is not rewritten; ``Inpainter.load`` applies
it to the cells it imagines (a ``meta["calibration"]`` inside the weights works too).

Reliability: ``reliability`` bins (p, outcome) pairs into equal-width bins and reports the
expected calibration error (ECE, the count-weighted mean |frequency - mean p| over bins);
``reliability_png`` draws the diagram.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import optimize

__all__ = [
    "Calibration",
    "sidecar_path",
    "load_sidecar",
    "fit_platt",
    "fit_isotonic",
    "reliability",
    "reliability_png",
    "EPS",
]

EPS = 1e-4  # probabilities are clipped to [EPS, 1 - EPS] before the logit


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), EPS, 1.0 - EPS)
    return np.log(p) - np.log1p(-p)


@dataclass(frozen=True)
class Calibration:
    """A monotone map of the obstacle probability.

    ``method="platt"``: ``p_cal = sigmoid(a * logit(p) + b)`` (identity at a = 1, b = 0).
    ``method="isotonic"``: piecewise-linear through the knots ``(xs, ys)`` (non-decreasing),
    flat beyond the first and last knot.
    """

    a: float = 1.0
    b: float = 0.0
    method: str = "platt"
    xs: tuple[float, ...] = ()
    ys: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.method == "platt":
            if not (math.isfinite(self.a) and self.a > 0 and math.isfinite(self.b)):
                raise ValueError(f"calibration needs a finite a > 0 and a finite b, got {self}")
        elif self.method == "isotonic":
            xs, ys = np.asarray(self.xs, float), np.asarray(self.ys, float)
            if (xs.size < 2 or xs.shape != ys.shape or np.any(np.diff(xs) < 0)
                    or np.any(np.diff(ys) < -1e-12) or ys.min() < 0 or ys.max() > 1):
                raise ValueError("isotonic calibration needs >= 2 sorted knots with values in "
                                 "[0, 1] that never decrease")
        else:
            raise ValueError(f"unknown calibration method {self.method!r} (platt, isotonic)")

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Probabilities (any shape; NaN stays NaN) -> calibrated, same shape, float32."""
        p = np.asarray(p, np.float32)
        if self.method == "isotonic":
            out = np.interp(np.nan_to_num(p, nan=0.0), self.xs, self.ys).astype(np.float32)
        else:
            z = self.a * _logit(p) + self.b
            out = (1.0 / (1.0 + np.exp(-z))).astype(np.float32)
        out[np.isnan(p)] = np.nan
        return out

    def to_dict(self) -> dict[str, Any]:
        if self.method == "isotonic":
            return {"method": "isotonic", "xs": [round(float(x), 6) for x in self.xs],
                    "ys": [round(float(y), 6) for y in self.ys]}
        return {"method": "platt", "a": float(self.a), "b": float(self.b)}

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> Calibration | None:
        """The calibration stored in a weights' meta (or a sidecar's ``calibration``), or None."""
        c = meta.get("calibration")
        if not isinstance(c, dict):
            return None
        if c.get("method") == "platt":
            return cls(float(c["a"]), float(c["b"]))
        if c.get("method") == "isotonic":
            return cls(method="isotonic", xs=tuple(float(x) for x in c["xs"]),
                       ys=tuple(float(y) for y in c["ys"]))
        raise ValueError(f"unknown calibration method {c.get('method')!r}")


def fit_isotonic(p: np.ndarray, y: np.ndarray, bins: int = 200) -> Calibration:
    """Isotonic regression of outcomes ``y`` (N,) bool on probabilities ``p`` (N,), on
    ``bins`` quantile bins (``scipy.optimize.isotonic_regression``, count-weighted), as knots
    at each bin's mean p."""
    p = np.asarray(p, np.float64).reshape(-1)
    y = np.asarray(y, bool).reshape(-1)
    if p.shape != y.shape or p.size == 0:
        raise ValueError(f"need equal, non-empty p and y, got {p.shape} and {y.shape}")
    order = np.argsort(p, kind="stable")
    groups = np.array_split(order, min(bins, p.size))
    xs = np.array([p[g].mean() for g in groups])
    fr = np.array([y[g].mean() for g in groups])
    w = np.array([len(g) for g in groups], float)
    ys = optimize.isotonic_regression(fr, weights=w, increasing=True).x
    # Knots at 0 and 1 so every input maps inside the fitted range.
    xs = np.concatenate([[0.0], xs, [1.0]])
    ys = np.concatenate([[ys[0]], ys, [ys[-1]]])
    return Calibration(method="isotonic", xs=tuple(xs.tolist()),
                       ys=tuple(np.clip(ys, 0.0, 1.0).tolist()))


def sidecar_path(weights: str | Path) -> Path:
    """``weights/inpaint.pt`` -> ``weights/inpaint.calibration.json``."""
    w = Path(weights)
    return w.with_name(w.stem + ".calibration.json")


def load_sidecar(weights: str | Path, version: str) -> Calibration | None:
    """The calibration stored beside ``weights``, or None when there is none. ValueError
    naming the file when it is unreadable or was fitted for other weights (``version``)."""
    import json

    path = sidecar_path(weights)
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        cal = Calibration.from_meta({"calibration": doc["calibration"]})
        fitted_for = str(doc["weights_version"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a readable calibration file ({exc})") from exc
    if fitted_for != version:
        raise ValueError(
            f"{path}: fitted for weights version {fitted_for}, but {Path(weights).name} is "
            f"version {version}; rerun 'imagine calibrate' or remove the file"
        )
    return cal


def fit_platt(p: np.ndarray, y: np.ndarray, max_samples: int = 2_000_000, seed: int = 0
              ) -> Calibration:
    """Fit (a, b) by maximum likelihood on probabilities ``p`` (N,) and outcomes ``y`` (N,)
    bool (True = obstacle). At most ``max_samples`` pairs are used (a seeded subsample)."""
    p = np.asarray(p, np.float64).reshape(-1)
    y = np.asarray(y, bool).reshape(-1)
    if p.shape != y.shape or p.size == 0:
        raise ValueError(f"need equal, non-empty p and y, got {p.shape} and {y.shape}")
    if y.all() or not y.any():
        raise ValueError("calibration needs both obstacle and free outcomes")
    if p.size > max_samples:
        idx = np.random.default_rng(seed).choice(p.size, max_samples, replace=False)
        p, y = p[idx], y[idx]
    z = _logit(p)
    t = y.astype(np.float64)

    def nll(theta: np.ndarray) -> tuple[float, np.ndarray]:
        s = theta[0] * z + theta[1]
        # log(1 + exp(s)) - t * s, stably
        loss = np.logaddexp(0.0, s) - t * s
        q = 1.0 / (1.0 + np.exp(-s))
        g = q - t
        return float(loss.mean()), np.array([(g * z).mean(), g.mean()])

    res = optimize.minimize(nll, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B",
                            bounds=[(1e-3, 100.0), (-50.0, 50.0)])
    return Calibration(float(res.x[0]), float(res.x[1]))


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> dict[str, Any]:
    """Reliability of probabilities ``p`` (N,) against outcomes ``y`` (N,) bool.

    -> {"ece", "n", "bins": [{"lo", "hi", "count", "mean_p", "frequency"}]} (empty bins have
    null mean_p / frequency). ECE is in [0, 1].
    """
    p = np.clip(np.asarray(p, np.float64).reshape(-1), 0.0, 1.0)
    y = np.asarray(y, bool).reshape(-1)
    if p.shape != y.shape:
        raise ValueError(f"p {p.shape} and y {y.shape} differ")
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    count = np.bincount(idx, minlength=bins)
    sum_p = np.bincount(idx, weights=p, minlength=bins)
    sum_y = np.bincount(idx, weights=y.astype(np.float64), minlength=bins)
    out = []
    ece = 0.0
    for k in range(bins):
        n = int(count[k])
        mp = float(sum_p[k] / n) if n else None
        fr = float(sum_y[k] / n) if n else None
        if n:
            ece += n * abs(fr - mp)  # type: ignore[operator]
        out.append({"lo": float(edges[k]), "hi": float(edges[k + 1]), "count": n,
                    "mean_p": mp, "frequency": fr})
    total = int(count.sum())
    return {"ece": ece / total if total else float("nan"), "n": total, "bins": out}


def reliability_png(curves: dict[str, dict[str, Any]], path: str | Path, title: str) -> None:
    """Draw reliability diagrams (one line per named ``reliability`` result) to a PNG,
    written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.atomic import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(5, 5), dpi=110)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect")
    for name, rel in curves.items():
        xs = [b["mean_p"] for b in rel["bins"] if b["count"]]
        ys = [b["frequency"] for b in rel["bins"] if b["count"]]
        ax.plot(xs, ys, marker="o", lw=1.5, label=f"{name} (ECE {100 * rel['ece']:.1f} %)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted obstacle probability")
    ax.set_ylabel("observed obstacle frequency")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def collect_outcomes(
    files: list[Path], inpainter: Any, target: str = "voxel", progress: bool = True,
    max_per_pair: int = 20_000, seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``inpainter`` on pair files -> (p (N,) float32, obstacle outcome (N,) bool) over the
    mask cells whose truth (``target``: voxel or world) is known; at most ``max_per_pair``
    cells a pair (seeded subsample), so every frame weighs about the same."""
    from tqdm import tqdm

    from perception.inpainting.data import load_pair
    from perception.labels import OBSTACLE_TRAIN

    rng = np.random.default_rng(seed)
    ps: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    for f in tqdm(files, desc="calibration pairs", unit="pair", disable=not progress):
        inp, mask, tgt = load_pair(f, target)  # type: ignore[arg-type]
        res = inpainter(inp, mask)
        cells = mask & (inp == 0) & (tgt > 0) & ~np.isnan(res.obstacle_prob)
        p = res.obstacle_prob[cells]
        y = OBSTACLE_TRAIN[tgt[cells].astype(np.intp)]
        if p.size > max_per_pair:
            idx = rng.choice(p.size, max_per_pair, replace=False)
            p, y = p[idx], y[idx]
        ps.append(p.astype(np.float32))
        ys.append(y.astype(bool))
    if not ps:
        return np.zeros(0, np.float32), np.zeros(0, bool)
    return np.concatenate(ps), np.concatenate(ys)
