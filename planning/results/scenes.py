"""Which frames the planning study runs on, and how hard each one is.

Difficulty of a frame = the share of its hull that is unknown: mask cells / (mask cells +
observed cells), observed cells lying inside the hull by construction. The study sorts the
frames by difficulty (ties: sequence, frame) and takes ``n`` evenly spaced quantiles (ranks
``round(linspace(0, N - 1, n))``), so it spans easy to hard whatever ``N`` is. The chosen frames
fall into easy / medium / hard terciles by difficulty rank (``numpy.array_split`` of the
sorted list into three); the showcase scene of a bucket is its middle frame.

With several test sequences (held-out worlds) ``select_per_sequence`` shares the ``n`` scenes
out evenly between them (a sequence with fewer frames than its share gives the rest to the
others) and applies the quantile rule within each, so every world spans easy to hard; the
buckets are then terciles of the pooled selection.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.inpainting.data import find_pairs

__all__ = [
    "BUCKETS",
    "Frame",
    "difficulty",
    "load_frames",
    "select_scenes",
    "scene_quotas",
    "select_per_sequence",
    "assign_buckets",
    "showcase",
]

BUCKETS: tuple[str, ...] = ("easy", "medium", "hard")


@dataclass(frozen=True)
class Frame:
    """One BEV pair file and its difficulty."""

    path: Path
    sequence: str  # two digits
    frame: str  # six digits (the file stem)
    difficulty: float  # unknown share of the hull, 0..1

    @property
    def key(self) -> str:
        return f"{self.sequence}_{self.frame}"

    def to_dict(self) -> dict:
        return {"sequence": self.sequence, "frame": self.frame, "difficulty": self.difficulty}


def difficulty(classes: np.ndarray, mask: np.ndarray) -> float:
    """Unknown share of the hull of one map: (H, W) uint8 train ids, (H, W) bool mask -> 0..1
    (0 for a map with an empty hull)."""
    classes = np.asarray(classes)
    mask = np.asarray(mask, dtype=bool)
    if classes.shape != mask.shape:
        raise ValueError(f"classes {classes.shape} and mask {mask.shape} differ in shape")
    hole = mask & (classes == 0)
    hull = int(hole.sum()) + int((classes > 0).sum())
    return float(hole.sum()) / hull if hull else 0.0


def load_frames(root: str | Path, sequences: Sequence[str]) -> list[Frame]:
    """Every pair ``root/XX/*.npz`` of ``sequences`` with its difficulty (reads input and mask)."""
    frames = []
    for path in find_pairs(root, sequences):
        try:
            with np.load(path, allow_pickle=False) as z:
                d = difficulty(z["input"], z["mask"])
        except (KeyError, ValueError, OSError) as exc:
            raise ValueError(f"{path}: not a readable pair file ({exc})") from exc
        frames.append(Frame(path, path.parent.name, path.stem, d))
    return frames


def _sorted(frames: Sequence[Frame]) -> list[Frame]:
    return sorted(frames, key=lambda f: (f.difficulty, f.sequence, f.frame))


def select_scenes(frames: Sequence[Frame], n: int) -> list[Frame]:
    """``n`` frames at evenly spaced difficulty quantiles, easiest first (all when n >= N)."""
    if n < 1:
        raise ValueError(f"number of scenes must be >= 1, got {n}")
    ordered = _sorted(frames)
    if not ordered:
        return []
    idx = np.unique(np.round(np.linspace(0, len(ordered) - 1, min(n, len(ordered)))).astype(int))
    return [ordered[i] for i in idx]


def scene_quotas(available: dict[str, int], n: int) -> dict[str, int]:
    """Scenes per sequence: ``n`` shared out as evenly as the frames ``available`` per
    sequence allow (the earlier sequences take the remainder), all of a sequence's frames when
    it has fewer than its share. Sums to ``min(n, sum(available))``."""
    if n < 1:
        raise ValueError(f"number of scenes must be >= 1, got {n}")
    quota = dict.fromkeys(available, 0)
    left = min(n, sum(available.values()))
    while left:
        open_ = [s for s in sorted(available) if quota[s] < available[s]]
        share, extra = divmod(left, len(open_))
        for i, s in enumerate(open_):
            add = min(share + (i < extra), available[s] - quota[s])
            quota[s] += add
            left -= add
    return quota


def select_per_sequence(frames: Sequence[Frame], n: int) -> list[Frame]:
    """``select_scenes`` within each sequence on its ``scene_quotas`` share of ``n``, pooled
    and sorted easiest first (one sequence: exactly ``select_scenes(frames, n)``)."""
    by_seq: dict[str, list[Frame]] = {}
    for f in frames:
        by_seq.setdefault(f.sequence, []).append(f)
    quotas = scene_quotas({s: len(fs) for s, fs in by_seq.items()}, n)
    chosen = [f for s, fs in by_seq.items() if quotas[s] for f in select_scenes(fs, quotas[s])]
    return _sorted(chosen)


def assign_buckets(frames: Sequence[Frame]) -> dict[str, str]:
    """Frame key -> "easy" / "medium" / "hard": terciles by difficulty rank."""
    ordered = _sorted(frames)
    out: dict[str, str] = {}
    for name, part in zip(BUCKETS, np.array_split(np.arange(len(ordered)), 3), strict=True):
        for i in part:
            out[ordered[int(i)].key] = name
    return out


def showcase(frames: Sequence[Frame]) -> dict[str, Frame]:
    """Bucket -> its middle frame by difficulty (buckets with no frame are left out)."""
    buckets = assign_buckets(frames)
    out: dict[str, Frame] = {}
    for name in BUCKETS:
        members = [f for f in _sorted(frames) if buckets[f.key] == name]
        if members:
            out[name] = members[len(members) // 2]
    return out
